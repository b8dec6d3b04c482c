"""The command line the benchmark tools share: bad input, argparse's own refusals among them (an unknown flag, a
missing or malformed argument), is one line on stderr and exit code 2, never a usage block or a traceback."""

import argparse
import contextlib
import sys


class UsageError(Exception):
    """Bad input: one line on stderr, exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse with its errors raised as UsageError, so that `usage_errors` prints them as one line (--help still
    shows the usage)."""

    def error(self, message):
        raise UsageError(message)


@contextlib.contextmanager
def usage_errors(script):
    """Around a tool's parsing (or its whole main): a UsageError inside is one line on stderr and exit code 2."""
    try:
        yield
    except UsageError as e:
        print(f"{script}: error: {e}", file=sys.stderr)
        sys.exit(2)
