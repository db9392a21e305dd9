"""`python -m evaluation.ablations` moved to `python -m bench.ablations` (it trains, so it sits above the trainer)."""

import sys

if __name__ == "__main__":
    print("error: the ablation table is `python -m bench.ablations` now (same arguments)", file=sys.stderr)
    raise SystemExit(2)
