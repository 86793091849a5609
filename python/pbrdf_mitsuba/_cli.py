"""What the package's command-line entry points share: an argument parser
that answers a bad argument with one line and exit status 2, argument types
that validate, and a wrapper that turns a user error raised while running
(a bad file, a scene Mitsuba refuses) into one line and exit status 2.
Set PBRDF_DEBUG=1 to see tracebacks instead."""

from __future__ import annotations

import argparse
import os
import sys


class Parser(argparse.ArgumentParser):
    """argparse with defaults shown in --help and one-line errors."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def float_list(lo: float, hi: float, what: str):
    """A type: comma-separated numbers, each in the open interval (lo, hi)."""

    def parse(s: str) -> list[float]:
        out = []
        for item in s.split(","):
            try:
                v = float(item)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{what}: {item.strip()!r} is not a number") from None
            if not lo < v < hi:
                raise argparse.ArgumentTypeError(f"{what}: {v:g} is outside ({lo:g}, {hi:g})")
            out.append(v)
        return out

    return parse


def run(prog: str, body) -> int:
    """Runs ``body()``; a RuntimeError, ValueError or OSError (a user's bad
    input, as Mitsuba and the core report it) becomes one line on stderr and
    exit status 2."""
    try:
        return body()
    except (RuntimeError, ValueError, OSError) as e:
        if os.environ.get("PBRDF_DEBUG"):
            raise
        print(f"{prog}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
