"""The Python way in: the same keys as ``experiments/run.py``, without a command line.

- :func:`config`: the composed config of an entry point (``jaxugv/conf/<name>.yaml`` and the
  model's group file), with ``keys`` merged in; a key the config does not have is refused with
  the close matches (as on the command line: no key is silently ignored).
- :func:`scenario`: ``(problem, params)`` of one study point: the static
  :class:`~jaxugv.sim.problem.Problem` and the :class:`~jaxugv.sim.problem.ScenarioParams`
  that :func:`simulate` runs.
- :func:`simulate`: the jitted closed loop of one scenario (one compile per ``Problem``).
- :func:`run_study`: a study (lists are axes), run as ``run.py`` runs it, returning its
  :class:`~jaxugv.results.store.StudyResults`.

Keys with dots are given as ``**{"apf.radius": 2.0}`` or nested, ``apf={"radius": 2.0}``; both
may be mixed. ``model`` picks the vehicle's config group (``model=unicycle`` on the command line).
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping
from pathlib import Path

import jax

from jaxugv.sim import rollout
from jaxugv.sim.problem import Problem, ScenarioParams

CONFIG_MODULE = "jaxugv.conf"  # the packaged configs (a checkout's conf/ links there)


def _nested(keys: Mapping) -> dict:
    """``{"apf.radius": 2, "solver": {"tol": 1e-12}}`` -> ``{"apf": {"radius": 2}, "solver":
    {"tol": 1e-12}}`` (dotted and nested keys merged)."""
    out: dict = {}
    for key, value in keys.items():
        *parents, leaf = str(key).split(".")
        node = out
        for name in parents:
            node = node.setdefault(name, {})
        if isinstance(value, Mapping):
            node[leaf] = {**node.get(leaf, {}), **_nested(value)}
        else:
            node[leaf] = value
    return out


def _check_known(keys: Mapping, base: Mapping, entry: str) -> None:
    """Refuse a key that ``base`` does not have (it would be ignored)."""
    from jaxugv.studies.overrides import _unknown, config_keys

    known = config_keys(base)

    def walk(node: Mapping, prefix: str) -> None:
        for name, value in node.items():
            key = f"{prefix}{name}"
            if key not in known:
                raise _unknown(key, f"{key}={value!r}", known, entry)
            if isinstance(value, Mapping) and value:
                walk(value, key + ".")

    walk(keys, "")


def config(name: str = "config", **keys) -> dict:
    """The plain config (resolved dict) of ``jaxugv/conf/<name>.yaml`` with ``keys`` merged in,
    as hydra composes it for the entry point (``model`` selects the model group)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.initialize import get_gh_backup, restore_gh_from_backup
    from omegaconf import OmegaConf

    import jaxugv.studies.config  # noqa: F401  (registers the model plugins' config groups)

    keys = _nested(keys)
    model = keys.pop("model", None)
    overrides = [] if model is None else [f"model={model}"]
    caller = get_gh_backup()  # inside a hydra app: compose on our own, then give its state back
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(CONFIG_MODULE, version_base="1.3"):
            cfg = OmegaConf.to_container(compose(name, overrides=overrides), resolve=True)
    finally:
        restore_gh_from_backup(caller)
    cfg.pop("hydra", None)
    _check_known(keys, cfg, f"jaxugv/conf/{name}.yaml")
    return OmegaConf.to_container(OmegaConf.merge(cfg, keys), resolve=True)


def scenario(**keys) -> tuple[Problem, ScenarioParams]:
    """``(problem, params)`` of the one study point that ``keys`` define (every key not given
    takes its config default, and the model's where the config leaves it null), e.g.
    ``scenario(n_agents=6, scenario="robust", gamma=10.0, seed=42)``. A list-valued axis would
    define several points: use :func:`run_study` for those."""
    from jaxugv.studies.build import make_problem, point_params, study_points
    from jaxugv.studies.config import validate

    study = validate(config("config", **keys))
    points = study_points(study)
    if len(points) != 1:
        swept = ", ".join(study.swept)
        raise ValueError(f"keys {swept} are lists ({len(points)} study points): use run_study")
    return make_problem(study), point_params(study, points[0])


simulate = jax.jit(rollout.simulate, static_argnums=0)
simulate.__doc__ = """``simulate(problem, params) -> Trajectory``: the closed loop of one
scenario (:func:`jaxugv.sim.rollout.simulate`), jitted; one compile per ``problem``."""


def run_study(axes: Mapping | None = None, out_dir: str | Path | None = None, **keys):
    """Run a study as ``experiments/run.py`` does and return its
    :class:`~jaxugv.results.store.StudyResults` (``.to_dataframe()``: the ``metrics.csv``
    rows). ``axes`` and ``keys`` are config keys alike (a list value is an axis); ``out_dir``
    keeps the results store, ``metrics.csv``, ``results.npz`` and the figures there (a rerun
    resumes; :func:`jaxugv.load` reads it back). Without ``out_dir`` the study runs in a
    temporary directory, metrics only (``plots`` and ``animate`` off unless given)."""
    from jaxugv.studies.run import run

    merged = {**_nested(axes or {}), **_nested(keys)}
    if out_dir is not None:
        return run(config("config", **merged), Path(out_dir))["results"]
    merged = {"plots": False, "animate": False, **merged}
    with tempfile.TemporaryDirectory(prefix="jaxugv-") as tmp:
        return run(config("config", **merged), Path(tmp))["results"]
