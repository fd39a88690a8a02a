"""Progress of a chunked study: chunks done / total, UGV-steps per second, ETA.

:class:`Progress` is an ``on_chunk`` callback of :func:`jaxugv.runtime.chunks.run_chunked`. Each
finished
chunk updates the line, e.g. ``chunk 3/47 (6%) | 1.2e+05 UGV-steps/s | elapsed 1m02s | ETA
14m20s``: redrawn in place only if ``stream`` is a terminal, and written to ``logging`` (so it
lands in the hydra log) at most once every ``interval`` seconds (default 5; the first and the last
chunk always); the terminal line is redrawn at most every ``redraw`` seconds (default 0.2: a study
of 10^4 chunks of 20 ms would otherwise redraw 50 times a second). ``enabled=False`` silences
both.

The first computed chunk's time includes the compile, so neither the rate nor the ETA uses it
once a second chunk is done: the rate is the lanes of the later chunks (``lanes x
steps_per_lane``) over the time since the first one ended, and the ETA multiplies the chunks left
by their mean time. After the first chunk alone the line says ``compile included``.

A chunk that runs long (a big formation) also reports from inside its scan
(:meth:`Progress.sample`, fed by :mod:`jaxugv.sim.reporting`): ``chunk 1/1 | sample 400/1001 |
3.1e+05 UGV-steps/s | elapsed 41s | ETA 1m01s``, the rate over the samples since the chunk's first
report (the compile is over by then), the ETA the samples left at that rate.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TextIO

_log = logging.getLogger(__name__)


def format_duration(seconds: float) -> str:
    """``12s``, ``3m05s``, ``1h02m`` (``?`` when unknown)."""
    if seconds != seconds or seconds < 0 or seconds == float("inf"):
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class Progress:
    """Reporter for ``total`` chunks of lanes worth ``steps_per_lane`` UGV-steps each.

    ``done`` chunks were finished before (resumed); they count as done but not in the rate.
    """

    def __init__(
        self,
        total: int,
        steps_per_lane: int,
        *,
        done: int = 0,
        stream: TextIO | None = None,
        log: logging.Logger | None = _log,
        enabled: bool = True,
        clock: Callable[[], float] = time.monotonic,
        interval: float = 5.0,
        samples: int = 0,
        chunk_lanes: int = 1,
        redraw: float = 0.2,
    ):
        self.total, self.steps_per_lane, self.done = int(total), int(steps_per_lane), int(done)
        self.resumed = int(done)
        self.stream = stream if enabled and stream is not None and _isatty(stream) else None
        self.log = log if enabled else None
        self.clock = clock
        self.start = clock()
        self.lanes: list[int] = []  # lanes of each computed chunk
        self.stamps: list[float] = []  # clock at the end of each computed chunk
        self.interval = float(interval)
        self.logged_at = self.drawn_at = -float("inf")
        self.redraw = float(redraw)
        self.samples, self.chunk_lanes = int(samples), int(chunk_lanes)  # of a lane, a chunk
        self.in_chunk: tuple[float, int, int] | None = None  # (first report: clock, done), last

    def __call__(self, index: int, lanes, metrics=None) -> None:
        """``on_chunk(index, lanes, metrics)``: one more finished chunk."""
        self.done += 1
        self.lanes.append(len(lanes))
        self.stamps.append(self.clock())
        self.in_chunk = None
        self._show(self.line(), self.stamps[-1], last=self.done >= self.total)

    def sample(self, done: int) -> None:
        """In-scan report of the running chunk: ``done`` of its :attr:`samples` are finished
        (a repeat of the last count, from another device of the same call, is ignored)."""
        now = self.clock()
        if self.in_chunk is None:
            self.in_chunk = (now, done, done)
        elif done <= self.in_chunk[2]:
            return
        first_at, first, _ = self.in_chunk
        self.in_chunk = (first_at, first, done)
        rate = (done - first) / (now - first_at) if now > first_at else 0.0  # samples / s
        steps = rate * self.chunk_lanes * self.steps_per_lane / max(self.samples - 1, 1)
        left = (self.samples - done) + (self.total - self.done - 1) * self.samples
        eta = left / rate if rate > 0 else float("nan")
        line = (
            f"chunk {self.done + 1}/{self.total} | sample {done}/{self.samples} | "
            f"{steps:.3g} UGV-steps/s | elapsed {format_duration(now - self.start)} | "
            f"ETA {format_duration(eta)}"
        )
        self._show(line, now, last=False)

    def _show(self, line: str, now: float, *, last: bool) -> None:
        """The line to the log (at most every :attr:`interval` s, and the last) and terminal."""
        if self.log is not None and (now - self.logged_at >= self.interval or last):
            self.log.info("%s", line)
            self.logged_at = now
        if self.stream is not None and (now - self.drawn_at >= self.redraw or last):
            self.stream.write("\r" + line + "\x1b[K" + ("\n" if last else ""))
            self.stream.flush()
            self.drawn_at = now

    def skipped(self, index: int) -> None:
        """A chunk finished by an earlier run (resumed): done, but not in the rate."""
        self.done += 1
        self.resumed += 1

    @property
    def elapsed(self) -> float:
        return (self.stamps[-1] if self.stamps else self.clock()) - self.start

    @property
    def steady(self) -> bool:
        """Whether a computed chunk after the first (no compile in its time) is done."""
        return len(self.stamps) >= 2

    @property
    def rate(self) -> float:
        """UGV-steps per second: over the computed chunks after the first once there is one,
        else over the first (its compile included)."""
        if self.steady:
            seconds, lanes = self.stamps[-1] - self.stamps[0], sum(self.lanes[1:])
        else:
            seconds, lanes = self.elapsed, sum(self.lanes)
        return lanes * self.steps_per_lane / seconds if seconds > 0 else 0.0

    @property
    def eta(self) -> float:
        """Seconds left: chunks left x mean time per chunk (the first excluded once possible)."""
        left = self.total - self.done
        if left <= 0:
            return 0.0
        if not self.stamps:
            return float("nan")
        times = [b - a for a, b in zip([self.start, *self.stamps], self.stamps)]
        steady = times[1:] or times
        return left * sum(steady) / len(steady)

    def line(self) -> str:
        pct = 100.0 * self.done / self.total if self.total else 100.0
        resumed = f" ({self.resumed} resumed)" if self.resumed else ""
        compile = "" if self.steady or not self.stamps else " (compile included)"
        return (
            f"chunk {self.done}/{self.total} ({pct:.0f}%){resumed} | {self.rate:.3g} UGV-steps/s"
            f"{compile} | elapsed {format_duration(self.elapsed)} | ETA {format_duration(self.eta)}"
        )


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
