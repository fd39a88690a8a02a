"""No key is ignored: the command-line overrides of an entry point, checked before anything runs.

Hydra already refuses ``key=value`` for a key its config lacks, but it accepts what an entry
point would then silently ignore: an addition (``+foo=1``, ``++solver.segmnts=2``, a typo), a
key given twice (``gamma=5 gamma=12``: the last wins), a removal (``~gamma``: the code's
fallback replaces the config's default), a key of the shared config that this entry point never
reads (``worstcase.*`` for ``run.py``, ``seed`` for ``montecarlo.py``), and two keys of which
one overrides the other (``seeds`` with ``seed_list``). :func:`check` refuses each with a
:class:`~jaxugv.options.ConfigError` naming the key, before the config is validated or anything
is compiled. Hydra's own keys (``hydra.*``, ``hydra/...``) are hydra's business.

An entry point declares what it does not read as :class:`Keys` (``unread``: a key or a whole
section, with the reason shown to the user; ``exclusive``: keys that may not be given together).
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from jaxugv.options import ConfigError

#: The ``worstcase`` section of the shared config, which only the worst-case entry points read.
WORSTCASE_UNREAD = {"worstcase": "the worst-case search is experiments/worstcase.py"}
#: the entry points that do not split their study into jobs (run.py, montecarlo.py and
#: worstcase.py do)
SHARDS_UNREAD = dict.fromkeys(
    ("shard", "num_shards"),
    "only run.py, montecarlo.py and worstcase.py split a study into shards",
)


#: ``parquet``, which only the entry points that write metrics.csv from a study read
PARQUET_UNREAD = {"parquet": "only run.py and montecarlo.py write metrics.parquet"}


@dataclass(frozen=True)
class Keys:
    """What an entry point does with the keys of its composed config."""

    entry: str  # the script, as the user typed it (in messages)
    unread: Mapping[str, str] = field(default_factory=dict)  # key or section -> why / instead
    exclusive: tuple[tuple[str, str], ...] = ()  # pairs of keys not to be given together


def config_keys(cfg: Mapping, prefix: str = "") -> set[str]:
    """Every dotted key of a nested mapping, sections included (``{"a": {"b": 1}}``:
    ``{"a", "a.b"}``)."""
    keys = set()
    for name, value in cfg.items():
        key = f"{prefix}{name}"
        keys.add(key)
        if isinstance(value, Mapping):
            keys |= config_keys(value, key + ".")
    return keys


def _is_hydra(key: str) -> bool:
    return key == "hydra" or key.startswith(("hydra.", "hydra/"))


def _under(key: str, section: str) -> bool:
    return key == section or key.startswith(section + ".")


def _unknown(key: str, text: str, known: Iterable[str], entry: str) -> ConfigError:
    close = difflib.get_close_matches(key, sorted(known), n=3, cutoff=0.75)
    hint = f"; did you mean {' or '.join(close)}?" if close else ""
    return ConfigError(
        f"config key '{key}' ({text}) is not a key of {entry}: it would be ignored{hint}"
    )


def parse(overrides: Sequence[str]) -> list[tuple[str, str, str]]:
    """``(key, kind, text)`` of each override: kind ``change``, ``add`` (``+``), ``force_add``
    (``++``) or ``del`` (``~``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(list(overrides))
    return [(o.key_or_group, o.type.name.lower(), o.input_line) for o in parsed]


def check(
    overrides: Sequence[str],
    base: Mapping | Callable[[], Mapping],
    keys: Keys,
    groups: Iterable[str] = (),
) -> None:
    """Refuse an override that would be ignored (see the module docstring).

    ``base``: the entry point's config composed without the user's overrides (its config groups'
    choices kept), whose keys are the ones it knows. Under hydra, which has already refused a
    change of a key the config lacks, it may be a function that composes it: called only when an
    addition (``+``, ``++``) needs those keys (0.2 s of a warm run saved otherwise). ``groups``:
    the config group names (``model``), which an override may select."""
    known: set[str] | None = None

    def is_known(key: str) -> bool:
        nonlocal known
        if known is None:
            known = config_keys(base() if callable(base) else base) | set(groups)
        return key in known

    given: dict[str, str] = {}
    for key, kind, text in parse(overrides):
        if _is_hydra(key):
            continue
        if key in given:
            raise ConfigError(
                f"config key '{key}' is given twice ({given[key]}, {text}): give it once"
            )
        given[key] = text
        if kind == "del":
            raise ConfigError(
                f"config key '{key}' ({text}) cannot be removed: set it to a value (null where "
                "the key allows it)"
            )
        hydra_checked = kind == "change" and callable(base)
        if not hydra_checked and not is_known(key):
            raise _unknown(key, text, known, keys.entry)
        for section, why in keys.unread.items():
            if _under(key, section):
                raise ConfigError(f"config key '{key}' ({text}) is not read by {keys.entry}: {why}")
    for a, b in keys.exclusive:
        if a in given and b in given:
            raise ConfigError(
                f"config keys '{a}' and '{b}' are given together ({given[a]}, {given[b]}): "
                f"{keys.entry} reads one of them; give one"
            )


def check_hydra_job(keys: Keys) -> None:
    """:func:`check` the overrides of the running hydra job against its config file."""
    from hydra import compose
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    hc = HydraConfig.get()
    choices = {g: c for g, c in hc.runtime.choices.items() if not _is_hydra(g) and c is not None}
    overrides = [f"{g}={c}" for g, c in choices.items()]
    base = lambda: OmegaConf.to_container(
        compose(config_name=hc.job.config_name, overrides=overrides)
    )
    check(list(hc.overrides.task), base, keys, groups=choices)
