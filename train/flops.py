"""`python -m train.flops`, kept for the commands written before the FLOP model moved to model/flops.py."""

from model.flops import main

if __name__ == "__main__":
    main()
