"""`python -m data.ingest ph2d|egodex ...`: see data/ingest/__init__.py."""

import sys

from data.ingest.run import main

if __name__ == "__main__":
    sys.exit(main())
