"""The console scripts (``jaxugv-run``, ``jaxugv-thesis``, ...; ``pyproject.toml``) and the
``experiments/*.py`` scripts of a checkout: each runs one study pipeline of
:mod:`jaxugv.studies` on its packaged config (``jaxugv/conf/<name>.yaml``), with the same hydra
overrides, after :func:`jaxugv.runtime.host.entry_point` has set up the process.

The pipeline module is imported here, after the set-up, so nothing of it can start a JAX backend
before the host cores are exposed as devices.
"""

from __future__ import annotations

import importlib

from jaxugv.runtime.host import entry_point

# console script / experiments script -> the study module whose ``main`` it runs
ENTRY_POINTS = ("run", "thesis", "montecarlo", "worstcase", "tune", "horizon", "falsify", "minmax")
# console scripts of the tools around the studies (no experiments script, no hydra)
TOOLS = ("merge",)


def main(name: str):
    """Run the entry point ``name`` (one of :data:`ENTRY_POINTS`) on ``sys.argv``'s overrides."""
    if name not in ENTRY_POINTS:
        raise ValueError(f"entry point {name!r}: expected one of {', '.join(ENTRY_POINTS)}")
    return entry_point(importlib.import_module(f"jaxugv.studies.{name}").main)


def run():
    """``jaxugv-run KEY=VALUE ...``: one study from config (SPEC §9)."""
    return main("run")


def thesis():
    """``jaxugv-thesis``: the thesis reproduction, every study of chapter 3."""
    return main("thesis")


def montecarlo():
    """``jaxugv-montecarlo``: the study grid over many disturbance seeds, with statistics."""
    return main("montecarlo")


def worstcase():
    """``jaxugv-worstcase``: the worst bounded disturbance of every study point."""
    return main("worstcase")


def tune():
    """``jaxugv-tune``: the NMPC weights tuned by gradient through the closed loop."""
    return main("tune")


def horizon():
    """``jaxugv-horizon``: the horizon study (long horizons, multiple shooting)."""
    return main("horizon")


def falsify():
    """``jaxugv-falsify``: requirements falsified by the ARCH-COMP protocol, every method."""
    return main("falsify")


def minmax():
    """``jaxugv-minmax``: where the min-max game pays against the worst case, regime by regime."""
    return main("minmax")


def merge():
    """``jaxugv-merge OUT DIR... [--stats]``: run directories (shards, multirun jobs) merged,
    with ``--stats`` their Monte-Carlo statistics (no JAX: nothing to set up)."""
    from jaxugv.studies.merge import main as merge_main

    return merge_main()
