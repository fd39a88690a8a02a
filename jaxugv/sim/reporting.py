"""Samples done, reported from inside the closed-loop scan (a host callback).

A big chunk (a 10,000-agent formation is one lane) runs as one compiled call for minutes; the
chunk-level progress of :mod:`jaxugv.runtime.progress` would say nothing until it ends. With
``report_every = K > 0``, :func:`jaxugv.sim.rollout.fold_samples` counts its samples and, after
every ``K``-th, calls :func:`report` through ``jax.debug.callback``, which hands the count to the
listener of :func:`listening` (none: the report is dropped).

The callback returns nothing and reads only the sample counter, so the results are bit for bit
those of the loop without it (``tests/test_progress.py``). The compiled program depends on ``K``
only, not on the listener: every run with the same ``K`` shares it. A program with a host
callback cannot be serialized by ``jax.export``, so a reporting chunk program is traced afresh
in each process (:func:`jaxugv.runtime.chunks.compiled_batch`).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator

import jax
from jax import lax

_listener: Callable[[int], None] | None = None
_lock = threading.Lock()


def report(done: int) -> None:
    """Host side of the callback: ``done`` samples of the running chunk are finished."""
    listener = _listener
    if listener is not None:
        listener(int(done))


@contextlib.contextmanager
def listening(listener: Callable[[int], None] | None) -> Iterator[None]:
    """Send the in-scan reports of the calls run inside the block to ``listener(done)``."""
    global _listener
    with _lock:
        previous, _listener = _listener, listener
    try:
        yield
    finally:
        with _lock:
            _listener = previous


def after_sample(count, report_every: int):
    """In the scan: ``count + 1`` (samples done), reported when it is a multiple of
    ``report_every``."""
    done = count + 1
    due = done % report_every == 0
    lax.cond(due, lambda: jax.debug.callback(report, done), lambda: None)
    return done
