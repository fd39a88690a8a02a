"""Config helpers for tests: the repo's default config as a plain dict, with overrides.

The benchmarks import this module too, so it must not import ``conftest`` (whose set-up, the
suite's persistent compilation cache, would then serve and fill a benchmark's "cold" runs)."""

from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]  # the checkout

#: The ``compilation_cache`` of the studies the tests run in-process: the suite's own cache
#: (set by ``conftest``), so a warm suite loads their exported programs; ``None`` (no cache)
#: for the benchmarks, whose cold runs must stay cold.
STUDY_CACHE: str | None = None


def base_config(**overrides) -> dict:
    """The composed default config (``conf/config.yaml``) with top-level keys replaced."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose(config_name="config"), resolve=True)
    cfg.pop("hydra", None)
    cfg["compilation_cache"] = STUDY_CACHE  # never the user's cache
    cfg.update(overrides)
    return cfg


#: Solver options of a test that compares two paths (batch and solo, dense and neighbour lists,
#: chunk sizes, device counts, a hand solve) or finite differences: the absolute stop of SPEC
#: §2 (``solver.rtol = 0``). The default relative stop ends a solve anywhere below
#: ``tol + rtol |lam|``, so two paths that round apart may stop one iteration apart, ~1e-10
#: apart; with ``rtol = 0`` both reach the rounding floor and agree to it.
EXACT = {"rtol": 0.0}
