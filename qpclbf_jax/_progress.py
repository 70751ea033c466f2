"""Progress reporting for long work: stage messages and per-chunk bars (one implementation for the whole package).

`Progress` prints stage messages with the elapsed time. `Progress.chunks(label, total)` returns a
callable `update(done)` for work done in chunks (sweeps, Monte Carlo, experiments of a report,
tuning steps): on a terminal it redraws one bar line (`[#####.....] 3/10 chunks  0.8/s  ETA 9 s`),
otherwise (a log file, CI) it prints one line per update; with `enabled=False` it prints nothing.

The library's sweep functions take any `progress(done, total)` callable and call it on the host
after each chunk has finished computing (see `qpclbf_jax.sweep`), never from inside compiled code.
"""

import math
import sys
import time
from collections.abc import Callable

from ._interrupt import raise_if_interrupted

# Streams with a bar drawn in place and not yet ended by a newline (shared by every `Progress` on that stream).
_OPEN_BARS: set[int] = set()


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def format_bar(done: int, total: int, elapsed: float, unit: str = "chunks", width: int = 24, extra: str = "") -> str:
    """One progress line: bar, count, rate (per second) and the estimated time left."""
    filled = int(width * done / total) if total else width
    rate = done / elapsed if elapsed > 0 else math.inf
    eta = (total - done) / rate if rate > 0 and math.isfinite(rate) else math.inf
    rate_text = f"{rate:.3g}/s" if math.isfinite(rate) else "-/s"
    tail = f"  ETA {_duration(eta)}" if done < total else f"  {_duration(elapsed)}"
    return f"[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {unit}  {rate_text}{tail}{extra}"


class Progress:
    """Stage messages with the elapsed time, and chunk bars (to stderr by default).

    Args:
        enabled: False prints nothing (`--quiet`).
        stream: Where messages go (default `sys.stderr`).
        tty: Draw bars in place (carriage return) instead of a line per update; default: `stream.isatty()`.
    """

    def __init__(self, enabled: bool = True, stream=None, tty: bool | None = None):
        self.enabled = enabled
        self.stream = stream or sys.stderr
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty and isatty())
        self.tty = tty
        self.t0 = time.perf_counter()

    def __call__(self, message: str):
        """Print `message` with the elapsed time (on a terminal, over an open bar, which the next update redraws)."""
        raise_if_interrupted()  # a checkpoint: a Ctrl-C swallowed by compiled code stops the run here (`_interrupt`)
        if self.enabled:
            if id(self.stream) in _OPEN_BARS:
                self.stream.write("\r\033[K")
                _OPEN_BARS.discard(id(self.stream))
            print(f"[{time.perf_counter() - self.t0:7.1f} s] {message}", file=self.stream, flush=True)

    def end_bar(self):
        """End a bar left open (work stopped before `done == total`) with a newline."""
        if id(self.stream) in _OPEN_BARS:
            self.stream.write("\n")
            self.stream.flush()
            _OPEN_BARS.discard(id(self.stream))

    def chunks(self, label: str, unit: str = "chunks") -> Callable[[int, int], None]:
        """A `progress(done, total, extra="")` callable for work in chunks.

        Rates and ETAs are timed from its first call (`done = 0` once compiled, say) or, if that has
        `done > 0`, from this method's call. On a terminal the bar is redrawn in place and ended with a
        newline when `done == total`; otherwise each call prints one line.
        """
        start = [time.perf_counter(), False]

        def update(done: int, total: int, extra: str = ""):
            raise_if_interrupted()
            if not start[1]:
                start[1] = True
                if done == 0:
                    start[0] = time.perf_counter()
            if not self.enabled:
                return
            line = f"{label}: " + format_bar(done, total, time.perf_counter() - start[0], unit, extra=extra)
            if self.tty:
                self.stream.write("\r\033[K" + line + ("\n" if done >= total else ""))
                (_OPEN_BARS.discard if done >= total else _OPEN_BARS.add)(id(self.stream))
            else:
                self.stream.write(f"[{time.perf_counter() - self.t0:7.1f} s] {line}\n")
            self.stream.flush()

        return update
