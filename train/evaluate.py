"""`python -m train.evaluate`, kept for the commands written before the evaluation moved to evaluation/evaluate.py."""

from evaluation.evaluate import main

if __name__ == "__main__":
    raise SystemExit(main())
