"""``python experiments/minmax.py [KEY=VALUE ...]``: where the min-max game pays against the
worst bounded disturbance (issue 24, item 5).

A **regime** is one combination of

- ``minmax.starts``: ``tracking``, the config's ``start`` and ``master_ref`` (the thesis: a
  transient from the start line to the reference); ``regulation``, the reference at the master's
  start and the followers on their slots (``start: slots``), so that the undisturbed run has no
  error and every bit of damage is the disturbance's;
- ``minmax.players``: ``unbounded``, the thesis' player ``w* = lam / (2 gamma)`` (2.2.6);
  ``bounded``, ``w*`` clipped to the plant's own box (``w_bound = w_bar * w_scale``, SPEC §3);
- ``minmax.Tp`` (the horizon), ``minmax.w_scales`` (the plant's bound ``w_bar * w_scale``) and
  ``minmax.damages`` (the damage of the worst-case study: ``tracking``, ``final_error``,
  ``min_distance``).

The **controllers** of a regime: plain NMPC (``gamma = inf``); the game at ``gamma = f gamma_c``
for every ``f`` of ``minmax.gamma_factors``, where ``gamma_c`` is the regime's linearised
critical gamma (:func:`critical_gamma`: the largest over the model's channels and the agents'
reference headings at ``Tp``, SPEC §3, §11), so that the sweep starts just above the point where
the game loses its saddle point whatever the horizon; and, with ``minmax.tuned`` (the
``tuning.json`` of ``tune.py worst_case=true``), the worst-case-tuned weights (its
``weights_final``; plain NMPC where its gamma went to infinity).

Each regime is one worst-case study (:mod:`jaxugv.studies.worstcase`: the Monte-Carlo draws, the
attack, the game's own ``w*`` replayed, the worst known of them) in ``regimes/<name>/`` (the
tuned controller in ``regimes/<name>/tuned/``), so a rerun in the same run directory resumes
every finished regime through its results store. Every regime's config is validated before the
first compile.

Writes

- ``minmax.csv``: one row per (regime, controller): the regime's columns (``regime, start,
  player, Tp, w_scale, damage, gamma_c``), ``controller`` (``plain``, ``game``, ``tuned``),
  ``gamma``, ``gamma_factor``, ``status`` (``diverged``: the worst known disturbance, or no
  disturbance at all, made it diverge), the point damages ``undisturbed``, ``worst`` (the worst
  known), ``added = worst - undisturbed``, ``worst_source``, ``attack``, ``mc_worst``,
  ``game_wstar``; against plain NMPC of the same regime ``worst_vs_plain = worst / plain - 1``
  and ``added_vs_plain``; and the game's predicted disturbance against the attack's, on the
  attack's worst run (:func:`wstar_alignment`): ``wstar_cosine``, ``wstar_rms_ratio`` and
  ``wstar_clipped`` (NaN for plain NMPC and for a diverged row);
- ``minmax.md``: per regime, plain NMPC's worst case against the best game's and the tuned
  weights', the change in per cent, and whether the game pays, costs or is even
  (:func:`verdict`);
- ``minmax.png`` (unless ``plots=false``): undisturbed against worst-known damage, one point per
  controller, the Pareto front marked, one panel per regime.
"""

from __future__ import annotations

import copy
import itertools
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig

from jaxugv.analysis import worstcase as wc
from jaxugv.analysis.worstcase import DAMAGES
from jaxugv.models.model import get_model
from jaxugv.ocp.robust import model_critical_gammas
from jaxugv.options import Options, fail, names, section
from jaxugv.results import store
from jaxugv.runtime.host import run_job
from jaxugv.studies import worstcase
from jaxugv.studies.config import Study, numbers, validate, validate_options, validate_worstcase
from jaxugv.studies.horizon import formation_headings
from jaxugv.studies.overrides import PARQUET_UNREAD, SHARDS_UNREAD, Keys
from jaxugv.studies.run import prepare_host

log = logging.getLogger(__name__)

TABLE = "minmax.csv"
REPORT = "minmax.md"
FIGURE = "minmax.png"
STARTS = ("tracking", "regulation")
PLAYERS = ("unbounded", "bounded")
REGIME_COLUMNS = ("regime", "start", "player", "Tp", "w_scale", "damage", "gamma_c")
COLUMNS = (
    *REGIME_COLUMNS, "controller", "gamma", "gamma_factor", "status", "undisturbed", "worst",
    "added", "worst_source", "attack", "mc_worst", "game_wstar", "worst_vs_plain",
    "added_vs_plain", "wstar_cosine", "wstar_rms_ratio", "wstar_clipped",
)  # fmt: skip


@dataclass(frozen=True)
class MinmaxOptions(Options):
    """The ``minmax`` keys (conf/minmax.yaml): the regimes and the controllers."""

    GROUP = "minmax"
    gamma_factors: tuple = (1.2, 1.5, 2.0, 4.0, 10.0)  # the game's gammas, x gamma_c
    starts: tuple = STARTS
    players: tuple = PLAYERS
    Tp: tuple = (0.1,)
    w_scales: tuple = (1.0, 3.0)
    damages: tuple = ("tracking", "final_error")
    tuned: str | None = None  # a tuning.json of tune.py worst_case=true (its weights_final)

    def __post_init__(self):
        key = self.key
        factors = tuple(numbers(key("gamma_factors"), self.gamma_factors, positive=True))
        if min(factors) <= 1.0:
            fail(key("gamma_factors"), list(factors), "every factor must be > 1: below the"
                 " critical gamma the game has no saddle point")  # fmt: skip
        self._set("gamma_factors", factors)
        self._set("Tp", tuple(numbers(key("Tp"), self.Tp, positive=True)))
        self._set("w_scales", tuple(numbers(key("w_scales"), self.w_scales, positive=True)))
        self._set("starts", names(key("starts"), self.starts, STARTS))
        self._set("players", names(key("players"), self.players, PLAYERS))
        self._set("damages", names(key("damages"), self.damages, DAMAGES))
        if self.tuned is not None and not isinstance(self.tuned, str):
            fail(key("tuned"), self.tuned, "must be the path of a tuning.json, or null")

    def regimes(self) -> list[Regime]:
        """Every regime, the innermost axis last (neighbours share their compiled programs)."""
        axes = (self.starts, self.players, self.Tp, self.damages, self.w_scales)
        return [Regime(s, p, t, d, w) for s, p, t, d, w in itertools.product(*axes)]


@dataclass(frozen=True)
class Regime:
    """One regime of the study (module docstring)."""

    start: str
    player: str
    Tp: float
    damage: str
    w_scale: float

    @property
    def name(self) -> str:
        return f"{self.start}_{self.player}_Tp{self.Tp:g}_{self.damage}_w{self.w_scale:g}"


@dataclass(frozen=True)
class Tuned:
    """The worst-case-tuned weights of a ``tuning.json``: Q, R, P, gamma (``inf``: plain)."""

    path: str
    Q: tuple
    R: tuple
    P: tuple
    gamma: float


def read_tuned(path: str | None, key: str = "minmax.tuned") -> Tuned | None:
    """The ``weights_final`` of the ``tuning.json`` at ``path`` (None: no tuned controller)."""
    if path is None:
        return None
    try:
        weights = json.loads(Path(path).expanduser().read_text())["weights_final"]
        vectors = {k: tuple(float(v) for v in weights[k]) for k in ("Q", "R", "P")}
        gamma = float(weights.get("gamma", "inf"))
    except (OSError, ValueError, KeyError, TypeError) as err:
        fail(key, path, f"must be a tuning.json with weights_final Q, R, P ({err})")
    return Tuned(str(path), **vectors, gamma=gamma)


def validate_minmax(cfg: dict) -> MinmaxOptions:
    """The ``minmax`` options of ``cfg``: every key known, every value checked by name."""
    section(cfg, "minmax", MinmaxOptions.keys(), "minmax.yaml")
    return MinmaxOptions.from_config(cfg)


# --------------------------------------------------------------------- the regimes' configs
def critical_gamma(study: Study) -> float:
    """The regime's linearised critical gamma: the largest of
    :func:`jaxugv.ocp.robust.model_critical_gammas` over the model's channels and the agents'
    reference headings (:func:`jaxugv.studies.horizon.formation_headings`) at the study's
    ``Tp`` (SPEC §3: below it the game's Riccati equation escapes within the horizon)."""
    model = get_model(study.model)
    tp = max(study.values("Tp"))
    radius = max(study.values("formation_radius"))
    headings = formation_headings(model, study.master_ref, study.n_agents, radius)
    return max(
        max(model_critical_gammas(model, study.Q, study.R, study.P, tp, float(h)).values())
        for h in np.unique(np.round(headings, 12))
    )


def regime_config(cfg: dict, regime: Regime) -> dict:
    """The worst-case study config of ``regime`` (controllers not set yet)."""
    sub = copy.deepcopy({k: v for k, v in cfg.items() if k != "minmax"})
    sub.update(Tp=regime.Tp, w_scale=regime.w_scale, plots=False)
    sub["worstcase"] = {**sub["worstcase"], "damage": regime.damage}
    w_bar = np.asarray(sub["w_bar"], dtype=float) * regime.w_scale
    sub["w_bound"] = w_bar.tolist() if regime.player == "bounded" else None
    if regime.start == "regulation":
        model = get_model(sub["model"])
        sub["master_ref"] = np.asarray(model.initial_states(sub["n_agents"]))[0].tolist()
        sub["start"] = "slots"
    return sub


def with_controllers(sub: dict, gammas, tuned: Tuned | None = None) -> dict:
    """``sub`` with its controllers: plain NMPC and the game at ``gammas``, or the tuned
    weights (plain NMPC where their gamma is infinite)."""
    sub = copy.deepcopy(sub)
    if tuned is None:
        sub.update(scenario=["nominal", "robust"], gamma=[float(g) for g in gammas])
        return sub
    sub.update(Q=list(tuned.Q), R=list(tuned.R), P=list(tuned.P), scenario="nominal")
    if np.isfinite(tuned.gamma):
        sub.update(scenario="robust", gamma=tuned.gamma)
    return sub


@dataclass(frozen=True)
class Plan:
    """A regime's worst-case configs, validated: the controllers' and (optionally) the tuned."""

    regime: Regime
    gamma_c: float
    controllers: dict
    tuned: dict | None


def plan(cfg: dict, opts: MinmaxOptions) -> list[Plan]:
    """Every regime's configs, each validated as its worst-case study validates it, all of them
    before the first critical gamma is computed (before anything is compiled)."""
    tuned = read_tuned(opts.tuned)
    regimes = opts.regimes()
    subs = [regime_config(cfg, regime) for regime in regimes]
    tuned_subs = [with_controllers(sub, (), tuned) if tuned else None for sub in subs]
    for s in [with_controllers(sub, [1.0]) for sub in subs] + [t for t in tuned_subs if t]:
        validate_worstcase(s, validate(s))
    plans = []
    for regime, sub, tuned_sub in zip(regimes, subs, tuned_subs):
        gamma_c = critical_gamma(validate(with_controllers(sub, [1.0])))
        controllers = with_controllers(sub, np.asarray(opts.gamma_factors) * gamma_c)
        plans.append(Plan(regime, gamma_c, controllers, tuned_sub))
    return plans


# --------------------------------------------------------------------- the rows
def wstar_alignment(raw: dict, table: dict, lane: int, w_bar: np.ndarray) -> tuple:
    """The game's prediction against the attack, on the attack's own worst run: the cosine of
    the game's ``w*`` (unclipped, recorded along that run) with the attack's profile, the ratio
    of their root-mean-squares (over time, agents and channels), and the share of ``w*``
    entries outside the plant's box ``w_bar [nw]``; NaN where ``w*`` is zero (plain NMPC)."""
    wstar = raw["wstar_on_attack"][lane]  # [T, N, nw]
    attack = raw["profiles"][lane, table["attack_restart"][lane]] * w_bar  # [K, Na, nw]
    attack = np.broadcast_to(np.asarray(wc.expand(attack, wstar.shape[0])), wstar.shape)
    a, b = np.linalg.norm(wstar), np.linalg.norm(attack)
    if not (a > 0 and b > 0 and np.isfinite(a * b)):
        return (float("nan"),) * 3
    cosine = float(np.sum(wstar * attack) / (a * b))
    return cosine, float(a / b), float(np.mean(np.abs(wstar) > w_bar))


def controller_rows(out: dict, kind: str, gamma_c: float) -> list[dict]:
    """The rows of the controllers of one worst-case run (its ``run`` result)."""
    batch, table, raw = out["batch"], out["table"], out["raw"]
    w_bar = worstcase.lane_bounds(batch)
    rows = []
    for lane, i in enumerate(batch.first):
        point = batch.points[int(i)]
        game = point.scenario == "robust"
        gamma = float(point.gamma) if game else float("inf")
        worst = float(table["point_damage_worst"][lane])
        undisturbed = float(table["point_damage_undisturbed"][lane])
        cosine, ratio, clipped = (
            wstar_alignment(raw, table, lane, w_bar[lane]) if np.isfinite(worst) else (np.nan,) * 3
        )  # a diverged run's w* says nothing about the game's prediction
        rows.append({
            "controller": kind if kind == "tuned" else "game" if game else "plain",
            "gamma": gamma,
            "gamma_factor": gamma / gamma_c,
            "status": "converged" if np.isfinite(worst) else "diverged",
            "undisturbed": undisturbed,
            "worst": worst,
            "added": worst - undisturbed if np.isfinite(worst) else float("inf"),
            "worst_source": worstcase.SOURCES[table["worst_source"][lane]],
            "attack": float(table["point_damage_attack"][lane]),
            "mc_worst": float(table["point_damage_mc_worst"][lane]),
            "game_wstar": float(table["point_damage_game_wstar"][lane]),
            "wstar_cosine": cosine,
            "wstar_rms_ratio": ratio,
            "wstar_clipped": clipped,
        })  # fmt: skip
    return rows


def _relative(value: float, plain: float) -> float:
    """``value / plain - 1``; ``inf`` for a diverged value, NaN against a diverged plain."""
    if not np.isfinite(plain) or plain == 0:
        return float("nan") if np.isfinite(value) or not np.isfinite(plain) else float("inf")
    return value / plain - 1.0 if np.isfinite(value) else float("inf")


def regime_rows(p: Plan, outs: list[dict]) -> list[dict]:
    """Every controller's row of regime ``p``, compared with its plain NMPC."""
    r = p.regime
    head = {"regime": r.name, "start": r.start, "player": r.player, "Tp": r.Tp,
            "w_scale": r.w_scale, "damage": r.damage, "gamma_c": p.gamma_c}  # fmt: skip
    rows = [*controller_rows(outs[0], "game", p.gamma_c)]
    if len(outs) > 1:
        rows += controller_rows(outs[1], "tuned", p.gamma_c)
    (plain,) = (row for row in rows if row["controller"] == "plain")
    for row in rows:
        row["worst_vs_plain"] = _relative(row["worst"], plain["worst"])
        row["added_vs_plain"] = _relative(row["added"], plain["added"])
    return [{**head, **row} for row in rows]


# --------------------------------------------------------------------- report and figure
#: The game pays in a regime when its best worst case is at least this much below plain NMPC's,
#: and costs when its best is this much above it; within it the two are even (the worst known
#: case is a lower bound found by a local search: a few per mille are not a difference).
MARGIN = 0.01


def verdict(change: float) -> str:
    """``pays``, ``even`` or ``costs`` for the best game's ``worst / plain - 1``
    (:data:`MARGIN`); ``diverges`` where every game diverged."""
    if not np.isfinite(change):
        return "diverges"
    return "pays" if change <= -MARGIN else "costs" if change >= MARGIN else "even"


def findings(rows: list[dict]) -> list[dict]:
    """Per regime: plain NMPC's worst case, the best game (the lowest worst case over the
    gammas), the tuned weights', each change against plain, and the :func:`verdict`."""
    out = []
    for name in dict.fromkeys(row["regime"] for row in rows):
        mine = [row for row in rows if row["regime"] == name]
        plain = next(row for row in mine if row["controller"] == "plain")
        games = [row for row in mine if row["controller"] == "game"]
        tuned = next((row for row in mine if row["controller"] == "tuned"), None)
        best = min(games, key=lambda row: (not np.isfinite(row["worst"]), row["worst"]))
        out.append({
            "regime": name, "plain": plain["worst"], "best_game": best["worst"],
            "best_factor": best["gamma_factor"], "best_change": best["worst_vs_plain"],
            "diverged_games": sum(row["status"] == "diverged" for row in games),
            "games": len(games), "verdict": verdict(best["worst_vs_plain"]),
            "wstar_cosine": best["wstar_cosine"], "wstar_rms_ratio": best["wstar_rms_ratio"],
            "tuned": tuned["worst"] if tuned else float("nan"),
            "tuned_change": tuned["worst_vs_plain"] if tuned else float("nan"),
        })  # fmt: skip
    return out


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:+.1f} %"


def report(rows: list[dict], opts: MinmaxOptions, study: Study, wall: float) -> str:
    """``minmax.md``: the regimes' findings (:func:`findings`) as one table."""
    found = findings(rows)
    factors = ", ".join(f"{f:g}" for f in opts.gamma_factors)
    lines = [
        "# Where the min-max game pays",
        "",
        f"{study.n_agents} agent(s), t_stop = {study.t_stop:g} s; game at gamma = f gamma_c,"
        f" f in {{{factors}}} (gamma_c: the regime's linearised critical gamma); the worst case"
        f" is the worst known of the worst-case study (the attack, the Monte-Carlo draws, the"
        f" game's w*). Tuned: {opts.tuned or 'none'}. Wall time {wall:.0f} s.",
        "",
        "| regime | plain worst | best game worst (f) | vs plain | the game | games diverged |"
        " w* cosine | w* rms ratio | tuned worst | vs plain |",
        "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for f in found:
        lines.append(
            f"| {f['regime']} | {f['plain']:.6g} | {f['best_game']:.6g} ({f['best_factor']:g}) |"
            f" {_pct(f['best_change'])} | {f['verdict']} | {f['diverged_games']}/{f['games']} |"
            f" {f['wstar_cosine']:.2f} | {f['wstar_rms_ratio']:.2f} | {f['tuned']:.6g} |"
            f" {_pct(f['tuned_change'])} |"
        )
    pays = [f["regime"] for f in found if f["verdict"] == "pays"]
    lines += ["", f"The game pays (its best worst case at least {MARGIN:.0%} below plain NMPC's)"
              f" in {len(pays)} of {len(found)} regimes" + (f": {', '.join(pays)}." if pays
              else ".")]  # fmt: skip
    return "\n".join(lines) + "\n"


def figure(rows: list[dict]):
    """One panel per regime: undisturbed against worst-known damage, one point per controller,
    the Pareto front marked (:func:`jaxugv.studies.worstcase.draw_pareto`)."""
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(row["regime"] for row in rows))
    cols = min(4, len(names))
    nrows = -(-len(names) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.4 * nrows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        mine = [row for row in rows if row["regime"] == name]
        labels = ["plain" if r["controller"] == "plain" else "tuned" if r["controller"] == "tuned"
                  else f"{r['gamma_factor']:g} gc" for r in mine]  # fmt: skip
        worstcase.draw_pareto(ax, np.array([r["undisturbed"] for r in mine]),
                              np.array([r["worst"] for r in mine]), labels)  # fmt: skip
        ax.set_title(name.replace("_", " "), fontsize=8)
    for ax in axes.ravel()[len(names) :]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------- the study
def run(cfg: dict, out_dir: Path) -> dict:
    """Validate every regime (before anything is compiled), run each as a worst-case study in
    ``out_dir/regimes/`` (resuming), write the files of the module docstring."""
    study = validate(cfg)
    opts = validate_minmax(cfg)
    run_opts = validate_options(cfg)
    plans = plan(cfg, opts)
    prepare_host(run_opts)
    out_dir = Path(out_dir)
    log.info("min-max study: %d regime(s) x (plain + %d games%s)", len(plans),
             len(opts.gamma_factors), " + tuned" if opts.tuned else "")  # fmt: skip
    t0, rows = time.perf_counter(), []
    for p in plans:
        t = time.perf_counter()
        where = out_dir / "regimes" / p.regime.name
        outs = [worstcase.run(p.controllers, where)]
        if p.tuned is not None:
            outs.append(worstcase.run(p.tuned, where / "tuned"))
        rows += regime_rows(p, outs)
        log.info("regime %s (gamma_c %.3g): %.1f s", p.regime.name, p.gamma_c,
                 time.perf_counter() - t)  # fmt: skip
    wall = time.perf_counter() - t0
    store.write_csv(out_dir / TABLE, rows, COLUMNS)
    text = report(rows, opts, study, wall)
    store.atomic_write(out_dir / REPORT, lambda fh: fh.write(text), binary=False)
    log.info("\n%s", text)
    if run_opts.plots:
        from jaxugv.viz import plotting

        plotting.save(figure(rows), out_dir / FIGURE)
    return {"rows": rows, "findings": findings(rows), "plans": plans, "wall_s": wall}


KEYS = Keys(
    "minmax.py",
    unread={
        **SHARDS_UNREAD,
        **PARQUET_UNREAD,
        "scenario": "the controllers are plain NMPC, the game (minmax.gamma_factors), the tuned",
        "gamma": "the game's gammas are minmax.gamma_factors x the regime's critical gamma",
        "Tp": "the horizons are minmax.Tp",
        "w_scale": "the disturbance bounds are minmax.w_scales",
        "w_bound": "the game's player is minmax.players",
        "worstcase.damage": "the damages are minmax.damages",
        **dict.fromkeys(
            ("record_every", "max_plots", "animate", "max_animations"),
            "the min-max study draws one figure, minmax.png",
        ),
    },
)


@hydra.main(config_path="../conf", config_name="minmax", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_job(run, cfg, log, KEYS)
