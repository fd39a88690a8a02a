"""Config helpers for tests: the repo's default config as a plain dict, with overrides."""

from conftest import ROOT
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf


def base_config(**overrides) -> dict:
    """The composed default config (``conf/config.yaml``) with top-level keys replaced."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose(config_name="config"), resolve=True)
    cfg.pop("hydra", None)
    cfg["compilation_cache"] = None  # tests stay hermetic: no persistent cache writes
    cfg.update(overrides)
    return cfg
