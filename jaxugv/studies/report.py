"""The reproduction report of the main job: Tables 3.1-3.12 (thesis beside jaxugv) and figures.

Host-side only: numpy in, markdown and PNG out. Every number of "ours" comes from the results
of :func:`jaxugv.studies.thesis.run_thesis`; the thesis' come from
:mod:`jaxugv.studies.thesis_values`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxugv import STATUS_NAMES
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


def _table(title: str, header: list[str], rows: list[list[str]]) -> str:
    lines = [
        f"**{title}**",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _max_diff(pairs) -> float:
    diffs = [abs(a - b) for a, b in pairs if np.isfinite(a) and np.isfinite(b)]
    return max(diffs, default=float("nan"))


def _rank(x) -> np.ndarray:
    return np.argsort(np.argsort(np.asarray(x)))


def _spearman(a, b) -> float:
    ra, rb = _rank(a).astype(float), _rank(b).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def write_report(path: Path, res: dict) -> None:
    """Write ``report.md`` for the results ``res`` of the main job."""
    main, reform = res["main"], res["reform"]
    study, th = res["study"], res["thesis"]
    w42 = np.asarray(main.params.w[main.lane("robust", scenario="nominal")]).reshape(-1, 2)[0]
    lanes = {
        "ideal": main.lane("robust", scenario="ideal"),
        "nominal": main.lane("robust", scenario="nominal"),
    }
    for g in th["gammas"]:
        lanes[g] = main.lane("robust", scenario="robust", gamma=float(g))
    out, diffs = [], {}

    out.append("# jaxugv reproduction of thesis chapter 3\n")
    out.append(
        f"Model and parameters of SPEC §1-§7: Q = {study.Q}, R = {study.R}, P = {study.P}, "
        f"Tp = {study.Tp}, Ts = {study.Ts}, {study.horizon_steps} RK4 steps per horizon, "
        f"u_max = {study.u_max}, seed {study.seed[0]}: w = ({w42[0]:.15f}, {w42[1]:.15f}). "
        f"Solver: {study.method}, tol {study.tol:g}. Errors are r - s at t = {study.t_stop:g} s; "
        "consumption is trapz(0:T-1, |u1|) as in the thesis. A study point that did not converge "
        "is shown by its status (SPEC §3) instead of numbers.\n"
    )
    out.append(
        "Wall time (compile included): "
        + "; ".join(f"{k}: {v:.1f} s" for k, v in res["timings"].items())
        + ".\n"
    )

    # Table 3.1 ----------------------------------------------------------------------------
    disc = reform.metrics["discrepancy"][0]
    rows = [[f"{i}", f"{tv.TABLE_3_1_DISCREPANCY[i]:.4f}", f"{disc[i]:.4f}"] for i in range(1, 6)]
    diffs["3.1"] = _max_diff((tv.TABLE_3_1_DISCREPANCY[i], disc[i]) for i in range(1, 6))
    out.append(
        _table(
            "Table 3.1: discrepancies (max - min master-follower distance) in the "
            f"re-formation (formed before restart: {res['formed']})",
            ["follower", "thesis", "jaxugv"],
            rows,
        )
    )

    # Table 3.2 ----------------------------------------------------------------------------
    rows = []
    for a in AGENTS:
        rows.append(
            [
                str(a),
                _fmt3(tv.TABLE_3_2_ERRORS["ideal"][a]),
                _ours3(main, lanes["ideal"], a),
                _fmt3(tv.TABLE_3_2_ERRORS["nominal"][a]),
                _ours3(main, lanes["nominal"], a),
                _fmt3(tv.TABLE_3_2_ERRORS["robust_4"][a]),
                _ours3(main, lanes[4.0], a),
            ]
        )
    diffs["3.2"] = _max_diff(
        (t, o)
        for key in ("ideal", "nominal")
        for a in AGENTS
        for t, o in zip(tv.TABLE_3_2_ERRORS[key][a], _errors(main, lanes[key], a))
    )
    out.append(
        _table(
            "Table 3.2: final errors (x, v, theta), ideal / nominal / robust gamma = 4",
            [
                "agent",
                "thesis ideal",
                "jaxugv ideal",
                "thesis nominal",
                "jaxugv nominal",
                "thesis robust 4",
                "jaxugv robust 4",
            ],
            rows,
        )
    )

    # Table 3.3 ----------------------------------------------------------------------------
    rows = [
        [
            str(a),
            _fmt3(tv.TABLE_3_3_ERRORS[10][a]),
            _ours3(main, lanes[10.0], a),
            _fmt3(tv.TABLE_3_3_ERRORS[25][a]),
            _ours3(main, lanes[25.0], a),
        ]
        for a in AGENTS
    ]
    diffs["3.3"] = _max_diff(
        (t, o)
        for g in (10, 25)
        for a in AGENTS
        for t, o in zip(tv.TABLE_3_3_ERRORS[g][a], _errors(main, lanes[float(g)], a))
    )
    out.append(
        _table(
            "Table 3.3: final errors, robust gamma = 10 and 25",
            ["agent", "thesis 10", "jaxugv 10", "thesis 25", "jaxugv 25"],
            rows,
        )
    )

    # Tables 3.4-3.6 -----------------------------------------------------------------------
    cons = main.metrics["consumption"]
    rows = [
        [str(a)]
        + sum(
            (
                [f"{tv.TABLE_3_4_CONSUMPTION[g][a]:.4f}", _ours_c(main, lanes[float(g)], a)]
                for g in (4, 10, 25)
            ),
            [],
        )
        for a in AGENTS
    ]
    diffs["3.4"] = _max_diff(
        (tv.TABLE_3_4_CONSUMPTION[g][a], cons[lanes[float(g)], a]) for g in (10, 25) for a in AGENTS
    )
    out.append(
        _table(
            "Table 3.4: consumption, robust gamma = 4, 10, 25",
            ["agent", "thesis 4", "jaxugv 4", "thesis 10", "jaxugv 10", "thesis 25", "jaxugv 25"],
            rows,
        )
    )
    rows = [
        [
            str(a),
            f"{tv.TABLE_3_5_CONSUMPTION_GAMMA_2[a]:.4e}",
            f"{_status(main, lanes[2.0])} (frozen at t = "
            f"{_freeze_time(main, lanes[2.0], study.Ts)})",
        ]
        for a in AGENTS
    ]
    out.append(
        _table(
            "Table 3.5: consumption, robust gamma = 2 (the thesis: 'very bad')",
            ["agent", "thesis", "jaxugv"],
            rows,
        )
    )
    rows = [
        [
            str(a),
            f"{tv.TABLE_3_6_CONSUMPTION['ideal'][a]:.4f}",
            _ours_c(main, lanes["ideal"], a),
            f"{tv.TABLE_3_6_CONSUMPTION['nominal'][a]:.4f}",
            _ours_c(main, lanes["nominal"], a),
        ]
        for a in AGENTS
    ]
    diffs["3.6"] = _max_diff(
        (tv.TABLE_3_6_CONSUMPTION[k][a], cons[lanes[k], a])
        for k in ("ideal", "nominal")
        for a in AGENTS
    )
    out.append(
        _table(
            "Table 3.6: consumption, ideal and nominal",
            ["agent", "thesis ideal", "jaxugv ideal", "thesis nominal", "jaxugv nominal"],
            rows,
        )
    )

    # Tables 3.7-3.12 (APF) ------------------------------------------------------------------
    g_apf = max(th["apf_gammas"])
    ms = [float(m) for m in th["apf_intensities"]]
    apf_status = []
    for number, (kind, source) in enumerate(
        [("errors", tv.APF_ERRORS), ("consumption", tv.APF_CONSUMPTION)]
    ):
        for k, r in enumerate(th["apf_radii"]):
            table_no = 7 + 3 * number + k
            header = ["agent"] + sum(([f"thesis m={m:g}", f"jaxugv m={m:g}"] for m in ms), [])
            rows, pairs = [], []
            for a in AGENTS:
                row = [str(a)]
                for m in ms:
                    lane = main.lane(
                        "apf", gamma=float(g_apf), apf_radius=float(r), apf_intensity=m
                    )
                    thesis = source[float(r)][m if m != int(m) else int(m)][a]
                    if kind == "errors":
                        row += [_fmt3(thesis), _ours3(main, lane, a)]
                        pairs += list(zip(thesis, _errors(main, lane, a)))
                    else:
                        row += [f"{thesis:.4f}", _ours_c(main, lane, a)]
                        pairs.append((thesis, float(cons[lane, a])))
                rows.append(row)
            diffs[f"3.{table_no}"] = _max_diff(pairs)
            out.append(
                _table(
                    f"Table 3.{table_no}: APF {kind}, r = {r:g} (thesis: gamma = 4; "
                    f"jaxugv: gamma = {g_apf:g})",
                    header,
                    rows,
                )
            )
    for g in th["apf_gammas"]:
        statuses = [
            _status(main, i)
            for i, p in enumerate(main.points)
            if p.study == "apf" and p.gamma == float(g)
        ]
        apf_status.append(
            f"gamma = {g:g}: "
            + ", ".join(f"{s} x {statuses.count(s)}" for s in sorted(set(statuses)))
        )
    out.append("APF grid statuses: " + "; ".join(apf_status) + ".\n")
    mind = [
        (p.apf_radius, p.apf_intensity, float(np.min(main.metrics["min_distance"][i])))
        for i, p in enumerate(main.points)
        if p.study == "apf" and p.gamma == float(g_apf)
    ]
    out.append(
        "Minimum inter-agent distance over the run (gamma = "
        f"{g_apf:g}), by (r, m): "
        + ", ".join(f"({r:g}, {m:g}): {d:.3f}" for r, m, d in mind)
        + ".\n"
    )

    out.append(_discussion(res, lanes, w42, diffs))
    out.append(_figure_list(path.parent))
    path.write_text("\n".join(out))


def _freeze_time(batch, lane, ts) -> str:
    status = np.asarray(batch.traj.status[lane])
    frozen = np.all(status == 2, axis=-1)
    return f"{ts * int(np.argmax(frozen)):.2f} s" if frozen.any() else "never"


def _discussion(res, lanes, w42, diffs) -> str:
    main, study, th = res["main"], res["study"], res["thesis"]
    A, B, D = channel_matrices("theta")
    q, r_, p = [study.Q[2]], [study.R[1]], [study.P[2]]
    offsets = {}
    for key, gamma in [("nominal", np.inf)] + [(g, g) for g in (10.0, 25.0)]:
        S = float(riccati_value(A, B, D, q, r_, p, gamma, study.Tp)[0, 0])
        offsets[key] = (
            -study.R[1] * float(w42[1]) / S,
            float(np.mean(main.metrics["err_theta"][lanes[key]])),
        )
    an = res["analytic"]
    lo, hi = res["critical_closed_loop"]
    cons = main.metrics["consumption"]
    order_ok = [
        bool(
            cons[lanes["ideal"], a]
            < cons[lanes[10.0], a]
            < cons[lanes[25.0], a]
            < cons[lanes["nominal"], a]
        )
        for a in AGENTS
    ]
    rho = _spearman(tv.TABLE_3_6_CONSUMPTION["nominal"], cons[lanes["nominal"]])
    ideal = lanes["ideal"]
    ideal_err = max(
        float(np.max(np.abs(main.metrics[k][ideal]))) for k in ("err_x", "err_v", "err_theta")
    )
    lines = ["## Discussion\n"]
    lines.append(
        "**Steady-state offsets.** At rest the controller must cancel the constant disturbance: "
        "u2 = -w2, so lam3(t_k) = 2 R22 w2, and the linear theta channel gives "
        "lam3 = 2 S(0) e with "
        "S(0) from the (game) Riccati equation over Tp. The theta error is therefore "
        "-R22 w2 / S(0), the same for every agent; v must be 0 at rest because xdot = v. Analytic "
        "vs jaxugv (mean over agents): "
        + "; ".join(
            f"{k if isinstance(k, str) else f'robust gamma = {k:g}'}: {a:.4f} vs {o:.4f}"
            for k, (a, o) in offsets.items()
        )
        + ". The thesis reports theta errors of -0.0357 (nominal), -0.0323 (gamma 10), -0.0343 "
        "(gamma 25) and v errors of -0.0051 for every agent: a nonzero v at rest is impossible "
        "under the stated model, and a theta offset of -0.0357 would need S(0) = "
        f"{-study.R[1] * float(w42[1]) / -0.0357:.1f} instead of the stated weights' "
        f"{-study.R[1] * float(w42[1]) / offsets['nominal'][0]:.1f}, so the thesis' simulation "
        "cannot have used exactly its stated equations and parameters (SPEC §8). Our largest "
        f"ideal error is {ideal_err:.1e} ({'below' if ideal_err < 1e-6 else 'above'} 1e-6); the "
        "thesis' reach 0.016 (its runs had not settled).\n"
    )
    below = [g for g in th["gammas"] if g < an["theta"]]
    statuses = {g: _status(main, lanes[g]) for g in th["gammas"]}
    lines.append(
        f"**Critical gamma.** Linearised about the reference, the theta-channel game has a saddle "
        f"point over Tp only for gamma > {an['theta']:.3f}; the x-v channel needs gamma > "
        + ", ".join(f"{g:.3f}" for g in an["xv"])
        + " for agents 0..5 (reference headings "
        + ", ".join(f"{t:.3f}" for t in an["theta_ref"])
        + " rad). Below critical under the stated model: gamma = "
        + ", ".join(f"{g:g}" for g in below)
        + " (no saddle point: the min-max problem is ill-posed over the horizon). jaxugv's "
        "statuses: "
        + ", ".join(f"gamma = {g:g}: {st}" for g, st in statuses.items())
        + f". The closed loop from the thesis' initial states is harsher: it diverges at gamma <= "
        f"{lo:.3f} and survives at gamma >= {hi:.3f} (bisection over batches of gammas; SPEC §3 "
        "quotes an independent implementation diverging at 7 and converging at 8). "
        + (
            "The thesis' 'best' gamma = 4, and its APF study at gamma = 4, are therefore not "
            "reproducible under the stated model; "
            if statuses.get(4.0) == "diverged"
            else "Our gamma = 4 did not diverge; "
        )
        + f"we set our gamma = {max(th['apf_gammas']):g} APF results beside its tables.\n"
    )
    lines.append(
        "**Orderings and trends.** Consumption ideal < robust 10 < robust 25 < nominal holds for "
        f"{sum(order_ok)} of 6 agents (thesis: all 6, with gamma 4 lowest). Agent ordering of "
        f"nominal consumption, Spearman rank correlation thesis vs jaxugv: {rho:.2f}. Largest "
        "absolute differences per table (converged entries): "
        + ", ".join(f"Table {k}: {v:.4g}" for k, v in diffs.items())
        + ".\n"
    )
    return "\n".join(lines)


def _figure_list(out_dir: Path) -> str:
    pngs = sorted(p.name for p in out_dir.glob("*.png"))
    return "## Figures\n\n" + "\n".join(f"![{n}]({n})" for n in pngs) + "\n"


def write_figures(out_dir: Path, res: dict) -> None:
    """Every figure of the report as PNG in ``out_dir``."""
    from jaxugv.viz import plotting

    main, reform, single, th = res["main"], res["reform"], res["single"], res["thesis"]
    ts = res["study"].Ts
    S, U, W = (np.asarray(x) for x in (main.traj.s, main.traj.u, main.traj.w_star))
    t = ts * np.arange(S.shape[1])
    save = lambda fig, name: plotting.save(fig, out_dir / name)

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
    save(plotting.plot_trajectories(S[f], "formation (3.14)"), "fig_3_14_formation_trajectory.png")
    save(
        plotting.plot_controls(t, U[f], "formation controls (3.15-3.16)"),
        "fig_3_15_formation_controls.png",
    )
    rs = np.asarray(reform.traj.s[0])
    save(
        plotting.plot_trajectories(rs, "re-formation (3.17)"), "fig_3_17_reformation_trajectory.png"
    )
    save(
        plotting.plot_master_distance(
            t, np.asarray(master_distance(rs)), "master-follower distance, re-formation (3.18-3.19)"
        ),
        "fig_3_18_reformation_distance.png",
    )

    lanes = {
        "ideal": main.lane("robust", scenario="ideal"),
        "nominal": main.lane("robust", scenario="nominal"),
    }
    for g in th["gammas"]:
        lanes[f"robust gamma={g:g}"] = main.lane("robust", scenario="robust", gamma=float(g))
    for name, lane in lanes.items():
        status = STATUS_NAMES[int(np.max(main.metrics["status"][lane]))]
        save(
            plotting.plot_trajectories(S[lane], f"{name} ({status}) (3.20-3.22)"),
            f"fig_3_20_{name.replace(' ', '_').replace('=', '')}_trajectory.png",
        )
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
    per = {k: cons[v] for k, v in lanes.items() if np.all(main.metrics["status"][v] == 0)}
    save(
        plotting.plot_series(
            list(AGENTS), per, "agent", "consumption", "consumption per agent (3.34)"
        ),
        "fig_3_34_consumption_per_agent.png",
    )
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
