"""The reproduction report of the main job: Tables 3.1-3.12 (thesis beside jaxugv) and figures.

Host-side only: numpy in, markdown and PNG out. Every number of "ours" comes from the results
of :func:`jaxugv.studies.thesis.run_thesis`; the thesis' come from
:mod:`jaxugv.studies.thesis_values`. The prose is in ``templates/thesis_*.md``, filled by
:func:`render_template` with values computed here; tables are built row by row
(:func:`markdown_table`) and reach a template as one value. The horizon study's report
(:mod:`jaxugv.studies.horizon`) uses the same two helpers.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from string import Template

import numpy as np

from jaxugv import STATUS_NAMES
from jaxugv.models.dynamics import THESIS
from jaxugv.ocp.robust import channel_matrices, riccati_value
from jaxugv.sim.metrics import master_distance
from jaxugv.studies import thesis_values as tv

AGENTS = range(6)


def _errors(batch, lane: int, agent: int) -> tuple[float, float, float]:
    m = batch.metrics
    return tuple(float(m[k][lane, agent]) for k in ("err_x", "err_v", "err_theta"))


def _status(batch, lane: int) -> str:
    worst = int(np.max(batch.metrics["status"][lane]))
    return STATUS_NAMES[worst]


def _fmt3(e) -> str:
    return "(" + ", ".join(f"{v:.4f}" for v in e) + ")"


def _ours3(batch, lane, agent) -> str:
    text = _fmt3(_errors(batch, lane, agent))
    return text if _status(batch, lane) == "converged" else f"{_status(batch, lane)}"


def _ours_c(batch, lane, agent) -> str:
    c = float(batch.metrics["consumption"][lane, agent])
    return f"{c:.4f}" if _status(batch, lane) == "converged" else f"{_status(batch, lane)}"


def render_template(name: str, **values) -> str:
    """The report template ``templates/name`` filled with ``values`` (:class:`string.Template`).

    A template's paragraphs (blocks between blank lines) are wrapped for reading: their lines are
    joined with one space before filling (a heading line stays a line of its own), so a report
    paragraph is one line and a value may be a multi-line block (a table). No trailing newline.
    """
    text = (files("jaxugv.studies") / "templates" / name).read_text(encoding="utf-8")
    paragraphs = [_unwrap(p) for p in text.strip("\n").split("\n\n")]
    return Template("\n\n".join(paragraphs)).substitute(values)


def _unwrap(paragraph: str) -> str:
    lines: list[str] = []
    for line in paragraph.split("\n"):
        if lines and not line.startswith("#") and not lines[-1].startswith("#"):
            lines[-1] += " " + line
        else:
            lines.append(line)
    return "\n".join(lines)


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table of ``rows`` under ``header`` (no trailing newline)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _table(title: str, header: list[str], rows: list[list[str]]) -> str:
    return f"**{title}**\n\n" + markdown_table(header, rows)


def _max_diff(pairs) -> float:
    diffs = [abs(a - b) for a, b in pairs if np.isfinite(a) and np.isfinite(b)]
    return max(diffs, default=float("nan"))


def _rank(x) -> np.ndarray:
    return np.argsort(np.argsort(np.asarray(x)))


def _spearman(a, b) -> float:
    ra, rb = _rank(a).astype(float), _rank(b).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def _lanes(main, th) -> dict:
    """Lanes of the robust comparison: ``"ideal"``, ``"nominal"`` and each gamma (a float)."""
    lanes = {
        "ideal": main.lane("robust", scenario="ideal"),
        "nominal": main.lane("robust", scenario="nominal"),
    }
    for g in th["gammas"]:
        lanes[g] = main.lane("robust", scenario="robust", gamma=float(g))
    return lanes


def write_report(path: Path, res: dict) -> None:
    """Write ``report.md`` for the results ``res`` of the main job."""
    main, study, th = res["main"], res["study"], res["thesis"]
    w42 = np.asarray(main.params.w[main.lane("robust", scenario="nominal")]).reshape(-1, 2)[0]
    lanes = _lanes(main, th)
    tables, diffs = _tables(res, lanes)
    statuses, distances = _apf_summary(main, th)
    text = render_template(
        "thesis_report.md",
        **_setup_values(study, w42),
        timings="; ".join(f"{k}: {v:.1f} s" for k, v in res["timings"].items()),
        tables="\n\n".join(tables),
        apf_statuses=statuses,
        apf_gamma=f"{max(th['apf_gammas']):g}",
        min_distances=distances,
        discussion=_discussion(res, lanes, w42, diffs),
        figures=figure_list(path.parent, "*.png"),
    )
    path.write_text(text + "\n")


def _setup_values(study, w42) -> dict:
    """The placeholders of the report's first paragraph: model, weights, solver."""
    return dict(
        Q=study.Q,
        R=study.R,
        P=study.P,
        Tp=study.Tp,
        Ts=study.Ts,
        horizon_steps=study.solver.horizon_steps,
        u_max=study.u_max,
        seed=study.seed[0],
        w1=f"{w42[0]:.15f}",
        w2=f"{w42[1]:.15f}",
        method=study.solver.method,
        tol=f"{study.solver.tol:g}",
        t_stop=f"{study.t_stop:g}",
    )


def _tables(res: dict, lanes: dict) -> tuple[list[str], dict]:
    """Tables 3.1-3.12 as Markdown, and the largest |thesis - jaxugv| of each (``diffs``)."""
    main, th = res["main"], res["thesis"]
    tables, diffs = [], {}
    for number, (text, diff) in [
        ("3.1", _table_3_1(res["reform"], res["formed"])),
        ("3.2", _table_3_2(main, lanes)),
        ("3.3", _table_3_3(main, lanes)),
        ("3.4", _table_3_4(main, lanes)),
        ("3.5", (_table_3_5(main, lanes, res["study"].Ts), None)),
        ("3.6", _table_3_6(main, lanes)),
    ]:
        tables.append(text)
        if diff is not None:
            diffs[number] = diff
    for number, text, diff in _apf_tables(main, th):
        tables.append(text)
        diffs[number] = diff
    return tables, diffs


def _table_3_1(reform, formed) -> tuple[str, float]:
    disc = reform.metrics["discrepancy"][0]
    rows = [[f"{i}", f"{tv.TABLE_3_1_DISCREPANCY[i]:.4f}", f"{disc[i]:.4f}"] for i in range(1, 6)]
    title = (
        "Table 3.1: discrepancies (max - min master-follower distance) in the re-formation "
        f"(formed before restart: {formed})"
    )
    diff = _max_diff((tv.TABLE_3_1_DISCREPANCY[i], disc[i]) for i in range(1, 6))
    return _table(title, ["follower", "thesis", "jaxugv"], rows), diff


def _error_columns(main, columns: list[tuple]) -> list[list[str]]:
    """Rows per agent of ``(thesis triple per agent, lane)`` column pairs."""
    return [
        [str(a)] + sum(([_fmt3(thesis[a]), _ours3(main, lane, a)] for thesis, lane in columns), [])
        for a in AGENTS
    ]


def _error_diff(main, columns: list[tuple]) -> float:
    return _max_diff(
        (t, o)
        for thesis, lane in columns
        for a in AGENTS
        for t, o in zip(thesis[a], _errors(main, lane, a))
    )


def _table_3_2(main, lanes: dict) -> tuple[str, float]:
    e = tv.TABLE_3_2_ERRORS
    compared = [(e["ideal"], lanes["ideal"]), (e["nominal"], lanes["nominal"])]
    rows = _error_columns(main, compared + [(e["robust_4"], lanes[4.0])])
    scenarios = ("ideal", "nominal", "robust 4")
    header = ["agent"] + [f"{who} {k}" for k in scenarios for who in ("thesis", "jaxugv")]
    title = "Table 3.2: final errors (x, v, theta), ideal / nominal / robust gamma = 4"
    return _table(title, header, rows), _error_diff(main, compared)


def _table_3_3(main, lanes: dict) -> tuple[str, float]:
    compared = [(tv.TABLE_3_3_ERRORS[g], lanes[float(g)]) for g in (10, 25)]
    header = ["agent", "thesis 10", "jaxugv 10", "thesis 25", "jaxugv 25"]
    title = "Table 3.3: final errors, robust gamma = 10 and 25"
    return _table(title, header, _error_columns(main, compared)), _error_diff(main, compared)


def _consumption_rows(main, columns: list[tuple]) -> list[list[str]]:
    """Rows per agent of ``(thesis consumption per agent, lane)`` column pairs."""
    return [
        [str(a)]
        + sum(([f"{thesis[a]:.4f}", _ours_c(main, lane, a)] for thesis, lane in columns), [])
        for a in AGENTS
    ]


def _consumption_diff(main, columns: list[tuple]) -> float:
    cons = main.metrics["consumption"]
    return _max_diff((thesis[a], cons[lane, a]) for thesis, lane in columns for a in AGENTS)


def _table_3_4(main, lanes: dict) -> tuple[str, float]:
    columns = [(tv.TABLE_3_4_CONSUMPTION[g], lanes[float(g)]) for g in (4, 10, 25)]
    header = ["agent", "thesis 4", "jaxugv 4", "thesis 10", "jaxugv 10", "thesis 25", "jaxugv 25"]
    title = "Table 3.4: consumption, robust gamma = 4, 10, 25"
    rows = _consumption_rows(main, columns)
    return _table(title, header, rows), _consumption_diff(main, columns[1:])


def _table_3_5(main, lanes: dict, ts: float) -> str:
    ours = f"{_status(main, lanes[2.0])} (frozen at t = {_freeze_time(main, lanes[2.0], ts)})"
    rows = [[str(a), f"{tv.TABLE_3_5_CONSUMPTION_GAMMA_2[a]:.4e}", ours] for a in AGENTS]
    title = "Table 3.5: consumption, robust gamma = 2 (the thesis: 'very bad')"
    return _table(title, ["agent", "thesis", "jaxugv"], rows)


def _table_3_6(main, lanes: dict) -> tuple[str, float]:
    columns = [(tv.TABLE_3_6_CONSUMPTION[k], lanes[k]) for k in ("ideal", "nominal")]
    header = ["agent", "thesis ideal", "jaxugv ideal", "thesis nominal", "jaxugv nominal"]
    title = "Table 3.6: consumption, ideal and nominal"
    return _table(title, header, _consumption_rows(main, columns)), _consumption_diff(main, columns)


def _apf_tables(main, th: dict) -> list[tuple[str, str, float]]:
    """Tables 3.7-3.12: ``(number, markdown, diff)``, errors then consumption, per radius."""
    g_apf = max(th["apf_gammas"])
    ms = [float(m) for m in th["apf_intensities"]]
    header = ["agent"] + sum(([f"thesis m={m:g}", f"jaxugv m={m:g}"] for m in ms), [])
    out = []
    for number, (kind, source) in enumerate(
        [("errors", tv.APF_ERRORS), ("consumption", tv.APF_CONSUMPTION)]
    ):
        for k, r in enumerate(th["apf_radii"]):
            lanes = [
                main.lane("apf", gamma=float(g_apf), apf_radius=float(r), apf_intensity=m)
                for m in ms
            ]
            thesis = [source[float(r)][m if m != int(m) else int(m)] for m in ms]
            columns = list(zip(thesis, lanes))
            if kind == "errors":
                rows, diff = _error_columns(main, columns), _error_diff(main, columns)
            else:
                rows, diff = _consumption_rows(main, columns), _consumption_diff(main, columns)
            table_no = f"3.{7 + 3 * number + k}"
            title = (
                f"Table {table_no}: APF {kind}, r = {r:g} (thesis: gamma = 4; "
                f"jaxugv: gamma = {g_apf:g})"
            )
            out.append((table_no, _table(title, header, rows), diff))
    return out


def _apf_summary(main, th: dict) -> tuple[str, str]:
    """The APF grid's statuses per gamma, and its minimum distances at the largest gamma."""
    apf_status = []
    for g in th["apf_gammas"]:
        statuses = [
            _status(main, i)
            for i, p in enumerate(main.points)
            if p.study == "apf" and p.gamma == float(g)
        ]
        counts = ", ".join(f"{s} x {statuses.count(s)}" for s in sorted(set(statuses)))
        apf_status.append(f"gamma = {g:g}: {counts}")
    g_apf = max(th["apf_gammas"])
    mind = [
        (p.apf_radius, p.apf_intensity, float(np.min(main.metrics["min_distance"][i])))
        for i, p in enumerate(main.points)
        if p.study == "apf" and p.gamma == float(g_apf)
    ]
    distances = ", ".join(f"({r:g}, {m:g}): {d:.3f}" for r, m, d in mind)
    return "; ".join(apf_status), distances


def _freeze_time(batch, lane, ts) -> str:
    status = np.asarray(batch.traj.status[lane])
    frozen = np.all(status == 2, axis=-1)
    return f"{ts * int(np.argmax(frozen)):.2f} s" if frozen.any() else "never"


_GAMMA_4 = {  # the discussion's sentence on the thesis' gamma = 4, by whether ours diverged
    True: "The thesis' 'best' gamma = 4, and its APF study at gamma = 4, are therefore not "
    "reproducible under the stated model;",
    False: "Our gamma = 4 did not diverge;",
}


def _discussion(res, lanes, w42, diffs) -> str:
    """The discussion section: steady-state offsets, critical gamma, orderings."""
    th = res["thesis"]
    return render_template(
        "thesis_discussion.md",
        **_offset_values(res, lanes, w42),
        **_critical_values(res, lanes),
        apf_gamma=f"{max(th['apf_gammas']):g}",
        **_ordering_values(res["main"], lanes),
        differences=", ".join(f"Table {k}: {v:.4g}" for k, v in diffs.items()),
    )


def _offset_values(res, lanes, w42) -> dict:
    """Analytic steady theta offsets ``-R22 w2 / S(0)`` beside ours, and the ideal error."""
    main, study = res["main"], res["study"]
    A, B, D = channel_matrices("theta")
    offsets = {}
    for key, gamma in [("nominal", np.inf)] + [(g, g) for g in (10.0, 25.0)]:
        weights = ([study.Q[2]], [study.R[1]], [study.P[2]])
        S = float(riccati_value(A, B, D, *weights, gamma, study.Tp)[0, 0])
        offsets[key] = (
            -study.R[1] * float(w42[1]) / S,
            float(np.mean(main.metrics["err_theta"][lanes[key]])),
        )
    ideal = lanes["ideal"]
    ideal_err = max(
        float(np.max(np.abs(main.metrics[k][ideal]))) for k in ("err_x", "err_v", "err_theta")
    )
    name = lambda k: k if isinstance(k, str) else f"robust gamma = {k:g}"
    return dict(
        offsets="; ".join(f"{name(k)}: {a:.4f} vs {o:.4f}" for k, (a, o) in offsets.items()),
        S_thesis=f"{-study.R[1] * float(w42[1]) / -0.0357:.1f}",
        S_ours=f"{-study.R[1] * float(w42[1]) / offsets['nominal'][0]:.1f}",
        ideal_err=f"{ideal_err:.1e}",
        ideal_side="below" if ideal_err < 1e-6 else "above",
    )


def _critical_values(res, lanes) -> dict:
    """Linearised critical gammas, our statuses by gamma and the closed-loop bracket."""
    main, th, an = res["main"], res["thesis"], res["analytic"]
    lo, hi = res["critical_closed_loop"]
    statuses = {g: _status(main, lanes[g]) for g in th["gammas"]}
    return dict(
        theta_critical=f"{an['theta']:.3f}",
        xv_critical=", ".join(f"{g:.3f}" for g in an["xv"]),
        headings=", ".join(f"{t:.3f}" for t in an["theta_ref"]),
        below=", ".join(f"{g:g}" for g in th["gammas"] if g < an["theta"]),
        statuses=", ".join(f"gamma = {g:g}: {st}" for g, st in statuses.items()),
        lo=f"{lo:.3f}",
        hi=f"{hi:.3f}",
        gamma_4=_GAMMA_4[statuses.get(4.0) == "diverged"],
    )


def _ordering_values(main, lanes) -> dict:
    """How many agents keep ideal < robust 10 < robust 25 < nominal, and the rank correlation."""
    cons = main.metrics["consumption"]
    order = [lanes["ideal"], lanes[10.0], lanes[25.0], lanes["nominal"]]
    ordered = sum(bool(np.all(np.diff(cons[order, a]) > 0)) for a in AGENTS)
    rho = _spearman(tv.TABLE_3_6_CONSUMPTION["nominal"], cons[lanes["nominal"]])
    return dict(ordered=ordered, rho=f"{rho:.2f}")


def figure_list(out_dir: Path, pattern: str) -> str:
    """The report's figure section body: every PNG of ``out_dir`` matching ``pattern``."""
    return "\n".join(f"![{n}]({n})" for n in sorted(p.name for p in out_dir.glob(pattern)))


def write_figures(out_dir: Path, res: dict) -> None:
    """Every figure of the report as PNG in ``out_dir``."""
    from jaxugv.viz import plotting

    save = lambda fig, name: plotting.save(fig, out_dir / name)
    t = res["study"].Ts * np.arange(np.shape(res["main"].traj.s)[1])
    _formation_figures(save, plotting, res, t)
    converged = _robust_figures(save, plotting, res)
    _gamma_figures(save, plotting, res["main"], t, converged)
    _apf_figures(save, plotting, res["main"], res["thesis"])


def _formation_figures(save, plotting, res: dict, t: np.ndarray) -> None:
    """Figures 3.10-3.19: the single UGV, the formation and the re-formation."""
    main, reform, single = res["main"], res["reform"], res["single"]
    ss, su = np.asarray(single.traj.s[0]), np.asarray(single.traj.u[0])
    save(
        plotting.plot_trajectories(ss, "single UGV (thesis fig. 3.10)"),
        "fig_3_10_single_trajectory.png",
    )
    save(
        plotting.plot_controls(t, su, "single UGV controls (3.11-3.12)"),
        "fig_3_11_single_controls.png",
    )
    f = main.lane("formation")
    S, U = np.asarray(main.traj.s[f]), np.asarray(main.traj.u[f])
    save(plotting.plot_trajectories(S, "formation (3.14)"), "fig_3_14_formation_trajectory.png")
    save(
        plotting.plot_controls(t, U, "formation controls (3.15-3.16)"),
        "fig_3_15_formation_controls.png",
    )
    rs = np.asarray(reform.traj.s[0])
    save(
        plotting.plot_trajectories(rs, "re-formation (3.17)"), "fig_3_17_reformation_trajectory.png"
    )
    save(
        plotting.plot_master_distance(
            t,
            np.asarray(master_distance(rs, model=THESIS)),
            "master-follower distance, re-formation (3.18-3.19)",
        ),
        "fig_3_18_reformation_distance.png",
    )


def _robust_figures(save, plotting, res: dict) -> dict:
    """Figures 3.20-3.22: one trajectory per scenario of the robust comparison, a diverged lane
    drawn up to its freeze; returns ``{name: lane}`` of the lanes that converged throughout."""
    main, ts = res["main"], res["study"].Ts
    name = lambda k: k if isinstance(k, str) else f"robust gamma={k:g}"
    lanes = {name(k): lane for k, lane in _lanes(main, res["thesis"]).items()}
    for name, lane in lanes.items():
        status = np.asarray(main.traj.status[lane])
        k = plotting.freeze_index(status)  # references where the drawn paths end
        fig = plotting.plot_trajectories(
            np.asarray(main.traj.s[lane]),
            f"{name} ({_status(main, lane)}) (3.20-3.22)",
            status=status,
            dt=ts,
            references=np.asarray(main.traj.ref[lane, -1 if k is None else k]),
        )
        save(fig, f"fig_3_20_{name.replace(' ', '_').replace('=', '')}_trajectory.png")
    return {k: v for k, v in lanes.items() if np.all(main.metrics["status"][v] == 0)}


def _gamma_figures(save, plotting, main, t: np.ndarray, converged: dict) -> None:
    """Figures 3.25-3.34: worst-case disturbance and consumption of the converged lanes."""
    W = np.asarray(main.traj.w_star)
    gam = sorted(
        (p.gamma, i)
        for i, p in enumerate(main.points)
        if p.study in ("robust", "critical")
        and p.scenario == "robust"
        and np.all(main.metrics["status"][i] == 0)
    )
    save(
        plotting.plot_disturbance(
            t,
            {f"gamma={g:g}": W[i, :, 0] for g, i in gam},
            "worst-case disturbance w*(t) of the master, converged gammas (3.25-3.31)",
        ),
        "fig_3_25_worst_case_disturbance.png",
    )
    cons = main.metrics["consumption"]
    if gam:
        save(
            plotting.plot_series(
                [g for g, _ in gam],
                {f"agent {a}": [cons[i, a] for _, i in gam] for a in AGENTS},
                "gamma",
                "consumption",
                "consumption vs gamma, converged lanes (3.33)",
            ),
            "fig_3_33_consumption_vs_gamma.png",
        )
    per = {k: cons[v] for k, v in converged.items()}
    save(
        plotting.plot_series(
            list(AGENTS), per, "agent", "consumption", "consumption per agent (3.34)"
        ),
        "fig_3_34_consumption_per_agent.png",
    )


def _apf_figures(save, plotting, main, th: dict) -> None:
    """Figures 3.38-3.52: the APF grid of trajectories, one figure per gamma."""
    S = np.asarray(main.traj.s)
    for g in th["apf_gammas"]:
        grid = {
            (p.apf_radius, p.apf_intensity): S[i]
            for i, p in enumerate(main.points)
            if p.study == "apf" and p.gamma == float(g)
        }
        save(
            plotting.plot_trajectory_grid(
                grid,
                [float(r) for r in th["apf_radii"]],
                [float(m) for m in th["apf_intensities"]],
                "r",
                "m",
                f"APF grid, robust gamma = {g:g} (3.38-3.52)",
            ),
            f"fig_3_38_apf_grid_gamma{g:g}.png",
        )
