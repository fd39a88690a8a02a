"""Validation of the run and Monte-Carlo keys: a ConfigError naming key and value, no compile
(``no_compile``, conftest: XLA's compile entry point raises), nothing written."""

import jax
import pytest
from tests_support import base_config

from jaxugv.studies import montecarlo
from jaxugv.studies.config import ConfigError, validate_montecarlo, validate_options
from jaxugv.studies.run import run


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("progress", "yes", "'progress' = 'yes': must be true or false"),
        ("resume", 1, "'resume' = 1: must be true or false"),
        ("chunk_size", 0, "'chunk_size' = 0: must be >= 1"),
        ("chunk_size", 2.5, "'chunk_size' = 2.5: must be an integer"),
        ("plots", "no", "'plots' = 'no'"),
        ("animate", "maybe", "'animate' = 'maybe': must be true or false"),
        ("max_animations", 0, "'max_animations' = 0: must be >= 1"),
    ],
)
def test_run_options_are_checked(key, value, message):
    with pytest.raises(ConfigError, match=message):
        validate_options(base_config(**{key: value}))


def test_run_option_defaults():
    opts = validate_options(base_config())
    assert (opts.chunk_size, opts.progress, opts.resume) == (256, True, True)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"seeds": 0}, "'seeds' = 0: must be >= 1"),
        ({"seeds": "many"}, "'seeds' = 'many': must be an integer"),
        ({"seeds": None}, "'seeds' = None"),
        ({"seed_list": []}, r"'seed_list' = \[\]: must be a non-empty list"),
        ({"seed_list": [1, 1]}, r"'seed_list' = \[1, 1\]: must not repeat a seed"),
        ({"seed_list": [3, -1]}, "'seed_list' = -1: must be >= 0"),
        ({"seed_list": [2**32]}, "'seed_list' = 4294967296: must be <= 4294967295"),
        ({"n_boot": 0}, "'n_boot' = 0: must be >= 1"),
        ({"boot_seed": -2}, "'boot_seed' = -2: must be >= 0"),
        ({"confidence": 1.0}, r"'confidence' = 1.0: must be in \(0, 1\)"),
        ({"confidence": 0}, "'confidence' = 0.0: must be > 0"),
        ({"mc_plots": "on"}, "'mc_plots' = 'on': must be true or false"),
    ],
)
def test_montecarlo_keys_are_checked(overrides, message):
    cfg = base_config(seeds=5, seed_list=None)
    cfg.update(overrides)
    with pytest.raises(ConfigError, match=message):
        validate_montecarlo(cfg)


def test_seed_count_and_list():
    assert validate_montecarlo(base_config(seeds=4)).seeds == (0, 1, 2, 3)
    assert validate_montecarlo(base_config(seeds=4, seed_list=[9, 2])).seeds == (9, 2)


@pytest.mark.parametrize("entry", ["run", "montecarlo"])
def test_bad_keys_stop_before_anything_runs(entry, no_compile, tmp_path):
    cfg = base_config(seeds=2, n_agents=1, t_stop=0.2, progress="loud")
    jax.clear_caches()  # no executable cached by an earlier test: every compile is seen
    with pytest.raises(ConfigError, match="'progress'"):  # no_compile: a compile raises instead
        (run if entry == "run" else montecarlo.run)(cfg, tmp_path)
    assert not any(tmp_path.iterdir()), "a refused config wrote results"  # no manifest, chunk
