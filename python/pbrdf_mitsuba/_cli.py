"""What the package's command-line entry points share: an argument parser
that answers a bad argument with one line and exit status 2, argument types
that validate, and a wrapper that turns a user error raised while running
(a bad file, a scene Mitsuba refuses) into one line and exit status 2.
Set PBRDF_DEBUG=1 to see tracebacks instead."""

from __future__ import annotations

import argparse
import os
import sys
import time


def command_name(module: str) -> str:
    """The name a command's messages start with: the console script's
    (``pbrdf-rig``) when run as one, else ``python -m module``."""
    name = os.path.basename(sys.argv[0])
    return name if name.startswith("pbrdf-") else f"python -m {module}"


class HelpFormatter(argparse.HelpFormatter):
    """Each option's help followed by its default, written as the option
    takes it (``91,46,46``), unless the help says what the default is or
    there is none to show (None, an empty list, a flag's)."""

    def _get_help_string(self, action):
        text, d = action.help or "", action.default
        if ("default" in text or d is None or d is argparse.SUPPRESS or (isinstance(d, list) and not d)
                or action.nargs == 0 or not (action.option_strings or action.nargs in ("?", "*"))):
            return text
        shown = lambda v: f"{v:g}" if isinstance(v, float) else str(v)  # noqa: E731
        value = ",".join(map(shown, d)) if isinstance(d, (list, tuple)) and not isinstance(d, Shard) else shown(d)
        return f"{text} (default: {value.replace('%', '%%')})"

    def _fill_text(self, text, width, indent):
        # Each line of a description or epilog wrapped on its own: a table keeps its rows and columns.
        import textwrap

        lines = []
        for line in text.splitlines():
            lead = indent + line[: len(line) - len(line.lstrip())]
            lines.append(textwrap.fill(line.strip(), width, initial_indent=lead, subsequent_indent=lead + "    "))
        return "\n".join(lines)


class Parser(argparse.ArgumentParser):
    """argparse with defaults shown in --help and one-line errors."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def subcommands(parser: argparse.ArgumentParser) -> dict:
    """A parser's subcommand parsers, by name."""
    return next(a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def percent(x) -> str:
    """A fraction as summaries and figures write it (one format: the same numbers in both)."""
    return "n/a" if x is None else f"{100 * x:.2f} %"


def positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def grid_shape(s: str) -> tuple[int, int, int]:
    """``--grid``/``--shape NPHI,NTHETAD,NTHETAH``: node counts of the KAIST grids."""
    try:
        v = tuple(int(x) for x in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NPHI,NTHETAD,NTHETAH, got {s!r}") from None
    if len(v) != 3 or min(v) < 2:
        raise argparse.ArgumentTypeError(f"expected three node counts ≥ 2 (φd, θd, θh), got {s!r}")
    return v


class Shard(tuple):
    """An ``I/N`` shard, shown in --help as the option takes it."""

    def __str__(self) -> str:
        return f"{self[0]}/{self[1]}"


def shard(s: str) -> tuple[int, int]:
    """``--shard I/N``: element I of a job array of N."""
    try:
        i, n = (int(v) for v in s.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n (e.g. 0/8), got {s!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"shard {s}: needs 0 ≤ i < n")
    return Shard((i, n))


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
    except BrokenPipeError:  # the reader went away (``| head``): not an error of the input
        sys.stderr.close()
        return 0
    except (RuntimeError, ValueError, OSError) as e:
        if os.environ.get("PBRDF_DEBUG"):
            raise
        print(f"{prog}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


#: Seconds between progress lines when standard error is not a terminal (a log file;
#: ``PBRDF_PROGRESS_INTERVAL`` sets it).
def _interval(default: float = 10.0) -> float:
    try:
        v = float(os.environ.get("PBRDF_PROGRESS_INTERVAL", default))
    except ValueError:
        return default
    return v if v >= 0 else default


LOG_INTERVAL = _interval()


class StatusLine:
    """A status line on stderr: rewritten in place on a terminal; where
    stderr is not one (a log file, a pipe), a line of its own at most every
    ``LOG_INTERVAL`` seconds, and the final one."""

    def __init__(self):
        try:
            self.tty = sys.stderr.isatty()
        except (AttributeError, ValueError):
            self.tty = False
        self.last = -float("inf")

    def show(self, text: str, final: bool = False) -> None:
        if self.tty:
            print(f"\r{text}  ", end="\n" if final else "", file=sys.stderr, flush=True)
        elif final or time.time() - self.last >= LOG_INTERVAL:
            print(text, file=sys.stderr, flush=True)
            self.last = time.time()


class Progress:
    """A progress bar on stderr (done/total, elapsed, ETA), shown once the
    work has run for a second (from the start with ``always``); a line per
    ``LOG_INTERVAL`` seconds where stderr is not a terminal."""

    def __init__(self, total: int, unit: str, done: int = 0, label: str = "", always: bool = False):
        self.total, self.unit, self.label = total, unit, label
        self.done, self.first, self.t0 = done, done, time.time()
        self.shown = False
        self.always = always
        self.line = StatusLine()
        self.show()

    def step(self, n: int = 1):
        self.done += n
        self.show()

    def show(self):
        el = time.time() - self.t0
        if not (self.always or self.shown or el > 1.0):
            return
        self.shown = True
        ran = self.done - self.first
        eta = el / ran * (self.total - self.done) if ran else float("nan")
        label = f"{self.label}: " if self.label else ""
        counts = f"{self.done}/{self.total} {self.unit}, {el:.0f} s, ETA {eta:.0f} s"
        bar = f"[{'#' * int(30 * self.done / max(self.total, 1)):<30}] " if self.line.tty else ""
        self.line.show(f"{label}{bar}{counts}", final=self.done >= self.total)


class busy:
    """``with busy("fill"):`` — for one long call with no steps to count
    (into the core): after a second, a status line on stderr with the
    elapsed time and ``status()``'s text, if given, updated each second
    until the call returns."""

    def __init__(self, label: str, status=None):
        self.label, self.status = label, status

    def __enter__(self):
        import threading

        self.stop = threading.Event()
        self.t0 = time.time()
        line = StatusLine()

        def tick():
            shown = False
            while not self.stop.wait(1.0):
                shown = True
                extra = f", {self.status()}" if self.status else ""
                line.show(f"{self.label}: running, {time.time() - self.t0:.0f} s{extra}")
            if shown:
                line.show(f"{self.label}: done in {time.time() - self.t0:.1f} s", final=True)

        self.thread = threading.Thread(target=tick, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()
        return False
