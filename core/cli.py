"""Command-line arguments checked as the run config is: a bad one is one line on stderr, exit 2, no usage dump
and no traceback. Number arguments take the config's domains (core.config_io.Domain.arg)."""

from __future__ import annotations

import argparse
import sys


class Parser(argparse.ArgumentParser):
    """argparse, with every usage error as `error: PROG: MESSAGE` (one line) and exit status 2."""

    def error(self, message: str):
        print(f"error: {self.prog}: {' '.join(message.split())}", file=sys.stderr)
        raise SystemExit(2)


def fail(parser: argparse.ArgumentParser, message: str):
    """A check argparse cannot express (a value against another): reported the same way."""
    parser.error(message)
