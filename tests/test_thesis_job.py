"""The main job end to end on a short horizon (t_stop = 0.5 s, one run shared by the module):
its outputs against what is independent of its code. The report's tables are metrics.csv's
numbers and the thesis' own (``../shared/thesis.md``); metrics.csv is SPEC §7 recomputed from
the job's trajectories; the lanes are the scenarios they claim (the seed-42 draw of SPEC §4,
``1 / gamma``, the APF grid); the report's analytic numbers are SPEC §8 / §3 computed with the
independent helpers of tests/helpers.py (the Riccati S(0) behind the offsets, the theta
channel's critical gamma in closed form, the x-v channel's from its escape time); every figure
is a PNG with content. The 40 s run is the main job itself:
nothing here settles in 0.5 s, so its SPEC §8 closed-loop targets are tested elsewhere
(test_rollout, test_extensions_loop)."""

import io
import math
import re
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import ROOT
from contracts import TAKE_LANES, Finished, ResumeContract
from helpers import riccati_S0, theta_critical_gamma_closed_form, xv_critical_gammas
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from PIL import Image

import jaxugv
from jaxugv.results.store import read_csv
from jaxugv.studies.thesis import run_thesis

pytestmark = pytest.mark.slow  # thesis-scale: the whole thesis job runs once for the module

THESIS_MD = ROOT.parent / "shared" / "thesis.md"
STATUS_ORDER = ("converged", "not_converged", "diverged")  # jaxugv.STATUS_NAMES, worst last
HALF_UNIT = 0.5e-4 * (1 + 1e-9)  # a value printed with 4 decimals is within this of the number


def _config() -> dict:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose(config_name="thesis"), resolve=True)
    cfg.pop("hydra", None)
    cfg["t_stop"] = 0.5  # short: the 40 s run is the main job itself
    cfg["thesis"]["critical_refine"] = 2
    return cfg


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """One run of the job; what it wrote, read back before any test touches the directory."""
    out = tmp_path_factory.mktemp("thesis")
    cfg = _config()
    res = run_thesis(cfg, out)
    return SimpleNamespace(
        cfg=cfg,
        out=out,
        res=res,
        report=(out / "report.md").read_text(),
        header=(out / "metrics.csv").read_text().splitlines()[0].split(","),
        rows=read_csv(out / "metrics.csv"),
        pngs={p.name: p.read_bytes() for p in out.glob("*.png")},
    )


# ---------------------------------------------------------------- parsing


def _number(cell: str):
    """A table cell as a float, a tuple of floats, or None (a label or a status)."""
    text = cell.replace("$", "").replace("\\mathrm{e}", "e").replace(" ", "").strip()
    if text.startswith("(") and text.endswith(")"):
        parts = text[1:-1].split(",")
        try:
            return tuple(float(p) for p in parts)
        except ValueError:
            return None
    try:
        return float(text)
    except ValueError:
        return None


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def report_tables(text: str) -> dict[int, tuple[list[str], list[list[str]]]]:
    """``{k: (header, rows)}`` of the report's "Table 3.k" markdown tables."""
    tables, lines = {}, text.splitlines()
    for i, line in enumerate(lines):
        hit = re.match(r"\*\*Table 3\.(\d+):", line)
        if hit:
            header = _cells(lines[i + 2])
            rows, j = [], i + 4
            while j < len(lines) and lines[j].startswith("|"):
                rows.append(_cells(lines[j]))
                j += 1
            tables[int(hit.group(1))] = (header, rows)
    return tables


def thesis_tables(text: str) -> dict[int, list[list]]:
    """``{k: columns}`` of the thesis' Table 3.k (the markdown table just above its caption):
    its numeric columns, each a list of per-agent values."""
    tables, lines = {}, text.splitlines()
    for i, line in enumerate(lines):
        hit = re.match(r"Table 3\.(\d+):", line)
        if not hit:
            continue
        j = i - 1
        while not lines[j].startswith("|"):
            j -= 1
        block = []
        while lines[j].startswith("|"):
            block.insert(0, [_number(c) for c in _cells(lines[j])])
            j -= 1
        rows = [r for r in block if any(v is not None for v in r)]
        columns = [list(col) for col in zip(*rows) if all(v is not None for v in col)]
        tables[int(hit.group(1))] = columns
    return tables


# ---------------------------------------------------------------- independent values


def w42() -> np.ndarray:
    """SPEC §4's seed-42 draw, MATLAB's ``rng(42); w = 0.2 * (-1 + 2 rand(2))``."""
    rs = np.random.RandomState(42)
    return 0.2 * np.array([-1.0 + 2.0 * rs.random_sample() for _ in range(2)])


def theta_S0(gamma: float | None, tp: float) -> float:
    """``S(0)`` of the theta channel's (game) Riccati equation over ``tp`` with the thesis
    weights (Q33 = 200, R22 = 15, P33 = 50; ``gamma = None``: plain NMPC)."""
    dw = None if gamma is None else [[1.0]]
    return float(
        riccati_S0([[0.0]], [[1.0]], [200.0], [15.0], [50.0], tp, Dw=dw, gamma=gamma)[0, 0]
    )


# ---------------------------------------------------------------- helpers


def rows_of(job, **where) -> list[dict]:
    """metrics.csv rows whose columns equal ``where`` (strings), ordered by agent."""
    hits = [r for r in job.rows if all(r[k] == v for k, v in where.items())]
    return sorted(hits, key=lambda r: int(r["agent"]))


def lane_status(rows) -> str:
    return max((r["status"] for r in rows), key=STATUS_ORDER.index)


def _g(value: float) -> str:
    return str(float(value))


# ---------------------------------------------------------------- tests


def test_report_has_every_table_and_figure(job):
    for k in range(1, 13):
        assert f"Table 3.{k}:" in job.report, k
    assert "Critical gamma" in job.report and "Steady-state offsets" in job.report
    for prefix in (
        "fig_3_10",
        "fig_3_14",
        "fig_3_17",
        "fig_3_18",
        "fig_3_20",
        "fig_3_25",
        "fig_3_34",
        "fig_3_38",
    ):
        assert any(n.startswith(prefix) for n in job.pngs), prefix
    studies = {r["study"] for r in job.rows}
    assert {"single", "formation", "reformation", "robust", "apf"} <= studies
    th = job.cfg["thesis"]
    n_apf = len(th["apf_gammas"]) * len(th["apf_radii"]) * len(th["apf_intensities"])
    assert sum(r["study"] == "apf" for r in job.rows) == 6 * n_apf
    assert job.res["resumed"] == {"main": 0, "second": 0, "single": 0}
    loaded = jaxugv.load(job.out)  # every call merged into the run dir's results.npz
    assert loaded.n_points == len({(r["study"], r["point"]) for r in job.rows})
    assert loaded.select(study="single").agent_counts.tolist() == [1]


def test_every_figure_is_a_png_with_content_and_listed_in_the_report(job):
    listed = re.findall(r"!\[([^\]]+)\]\(([^)]+)\)", job.report)
    assert sorted(src for _, src in listed) == sorted(job.pngs)
    for name, data in job.pngs.items():
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        with Image.open(io.BytesIO(data)) as im:
            im.verify()  # the chunks and their checksums are whole
        with Image.open(io.BytesIO(data)) as im:
            assert im.format == "PNG" and min(im.size) >= 200, (name, im.size)
            pixels = np.asarray(im.convert("L"))
        # something is drawn: not one colour, and a real share of the canvas is not background
        background = np.bincount(pixels.ravel()).argmax()
        assert np.mean(pixels != background) > 0.02, name


def test_report_tables_are_the_metrics_csv_numbers(job):
    tables = report_tables(job.report)
    th = job.cfg["thesis"]
    g_apf = max(th["apf_gammas"])

    def check(table: int, column: str, rows: list[dict], metric):
        header, body = tables[table]
        col = header.index(column)
        assert len(rows) == len(body) == (5 if table == 1 else 6), (table, column)
        status = lane_status(rows)
        for row, cell in zip(rows, body):
            if table != 1 and status != "converged":  # the status replaces the numbers
                assert cell[col] == status, (table, column, cell[col])
                continue
            got = _number(cell[col])
            want = (
                tuple(float(row[m]) for m in metric)
                if isinstance(metric, tuple)
                else float(row[metric])
            )
            assert np.all(np.abs(np.subtract(got, want)) <= HALF_UNIT), (table, column, got, want)

    err = ("err_x", "err_v", "err_theta")
    robust = dict(study="robust", scenario="robust", seed="42")
    followers = rows_of(job, study="reformation")[1:]
    check(1, "jaxugv", followers, "discrepancy")
    check(2, "jaxugv ideal", rows_of(job, study="robust", scenario="ideal"), err)
    check(2, "jaxugv nominal", rows_of(job, study="robust", scenario="nominal"), err)
    check(2, "jaxugv robust 4", rows_of(job, **robust, gamma=_g(4)), err)
    for g in (10, 25):
        check(3, f"jaxugv {g}", rows_of(job, **robust, gamma=_g(g)), err)
    for g in (4, 10, 25):
        check(4, f"jaxugv {g}", rows_of(job, **robust, gamma=_g(g)), "consumption")
    check(6, "jaxugv ideal", rows_of(job, study="robust", scenario="ideal"), "consumption")
    check(6, "jaxugv nominal", rows_of(job, study="robust", scenario="nominal"), "consumption")
    for k, r in enumerate(th["apf_radii"]):
        for m in th["apf_intensities"]:
            apf = rows_of(job, study="apf", gamma=_g(g_apf), apf_radius=_g(r), apf_intensity=_g(m))
            check(7 + k, f"jaxugv m={m:g}", apf, err)
            check(10 + k, f"jaxugv m={m:g}", apf, "consumption")

    # Table 3.5: gamma = 2's status and the time its lane froze (the sample after failed_at)
    gamma2 = rows_of(job, **robust, gamma=_g(2))
    failed_at = float(gamma2[0]["failed_at"])
    frozen = "never" if failed_at < 0 else f"{failed_at + job.cfg['Ts']:.2f} s"
    for cell in tables[5][1]:
        assert cell[2] == f"{lane_status(gamma2)} (frozen at t = {frozen})"

    # the APF statuses line and the minimum distances, per gamma and (r, m)
    for g in th["apf_gammas"]:
        lanes = {}
        for r in job.rows:
            if r["study"] == "apf" and r["gamma"] == _g(g):
                lanes.setdefault(r["point"], []).append(r)
        counts = {}
        for rows in lanes.values():
            counts[lane_status(rows)] = counts.get(lane_status(rows), 0) + 1
        line = ", ".join(f"{s} x {counts[s]}" for s in sorted(counts))
        assert f"gamma = {g:g}: {line}" in job.report
    for r in th["apf_radii"]:
        for m in th["apf_intensities"]:
            apf = rows_of(job, study="apf", gamma=_g(g_apf), apf_radius=_g(r), apf_intensity=_g(m))
            d = min(float(row["min_distance"]) for row in apf)
            hit = re.search(rf"\({r:g}, {m:g}\): ([0-9]+\.[0-9]+)", job.report)
            assert abs(float(hit.group(1)) - d) <= 0.5e-3 * (1 + 1e-9), (r, m)


def test_report_thesis_columns_are_the_thesis_tables(job):
    # the published numbers beside ours are the thesis' own (../shared/thesis.md, the table
    # above each caption), column by column, not only what experiments/thesis_values.py holds
    if not THESIS_MD.exists():
        pytest.skip(f"{THESIS_MD} not present")
    thesis = thesis_tables(THESIS_MD.read_text())
    for k, (header, body) in report_tables(job.report).items():
        cols = [i for i, h in enumerate(header) if h.startswith("thesis")]
        got = [[_number(row[i]) for row in body] for i in cols]
        assert got == thesis[k], k


def test_csv_metrics_are_spec_section_7_of_the_trajectories(job):
    # SPEC §7 recomputed with numpy from each call's trajectories, lane by lane: final error
    # r - s, trapz(0:T-1, |u1|), the closest other agent, the master-follower discrepancy.
    # Only rounding separates the two: a sum of ~50 terms each way, rtol 1e-12.
    res = job.res
    batches = [(res["main"], "0"), (res["reform"], "1"), (res["single"], "2")]
    offset = 0
    for batch, run in batches:
        traj = batch.traj
        for lane in range(np.asarray(traj.s).shape[0]):
            s, u, ref = (np.asarray(a[lane]) for a in (traj.s, traj.u, traj.ref))
            rows = rows_of(job, run=run, point=str(offset + lane))
            assert len(rows) == s.shape[1], (run, lane)
            x, theta = s[..., 0], s[..., 2]
            p = np.stack([x, x * np.tan(theta)], axis=-1)  # SPEC §1's planar position
            d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)  # [T, N, N]
            d[:, np.arange(s.shape[1]), np.arange(s.shape[1])] = np.inf
            to_master = np.linalg.norm(p - p[:, :1], axis=-1)
            e = ref[-1] - s[-1]
            a = np.abs(u[:, :, 0])
            expected = {
                "err_x": e[:, 0],
                "err_v": e[:, 1],
                "err_theta": e[:, 2],
                "consumption": a.sum(0) - 0.5 * (a[0] + a[-1]),
                "min_distance": d.min(axis=(0, 2)),
                "discrepancy": to_master.max(0) - to_master.min(0),
            }
            for name, want in expected.items():
                got = np.array([float(r[name]) for r in rows])
                np.testing.assert_allclose(
                    got, want, rtol=1e-12, atol=1e-12, err_msg=f"{run}/{lane} {name}"
                )
        offset += np.asarray(traj.s).shape[0]


def test_lanes_are_the_scenarios_they_claim(job):
    # each csv point's scenario, gamma, seed and APF setting is what its lane ran with: the
    # plant disturbance is SPEC §4's seed-42 draw (drawn here) or zero, 1/gamma is the game's
    main = job.res["main"]
    params, traj = main.params, main.traj
    w = w42()
    for lane in range(np.asarray(traj.s).shape[0]):
        rows = rows_of(job, run="0", point=str(lane))
        row = rows[0]
        plant_w = np.asarray(traj.w[lane])  # [T, N, 2]
        if row["scenario"] == "ideal":
            assert row["seed"] == "" and np.all(plant_w == 0.0), lane
        else:
            assert row["seed"] == "42"
            np.testing.assert_allclose(plant_w, np.broadcast_to(w, plant_w.shape), rtol=1e-15)
        inv_gamma = float(np.asarray(params.inv_gamma[lane]))
        if row["scenario"] == "robust":
            assert inv_gamma == pytest.approx(1.0 / float(row["gamma"]), rel=1e-15)
        else:
            assert row["gamma"] == "inf" and inv_gamma == 0.0
        if row["study"] == "apf":
            assert float(np.asarray(params.apf_radius[lane])) == float(row["apf_radius"])
            assert float(np.asarray(params.apf_intensity[lane])) == float(row["apf_intensity"])
        else:
            assert row["apf_radius"] == "" and row["apf_intensity"] == ""


def test_report_analytic_numbers_are_spec_sections_3_and_8(job):
    cfg = job.cfg
    Q, R, P, tp = (10000.0, 500.0, 200.0), (15.0, 15.0), (30.0, 50.0, 50.0), cfg["Tp"]
    w = w42()
    hit = re.search(r"seed 42: w = \(([-0-9.]+), ([-0-9.]+)\)", job.report)
    np.testing.assert_allclose([float(hit.group(1)), float(hit.group(2))], w, rtol=0, atol=5e-16)

    # SPEC §8: at rest u2 = -w2, lam3 = 2 R22 w2 = 2 S(0) e_theta, so e_theta = -R22 w2 / S(0)
    offsets = {
        "nominal": -R[1] * w[1] / theta_S0(None, tp),
        "robust gamma = 10": -R[1] * w[1] / theta_S0(10.0, tp),
        "robust gamma = 25": -R[1] * w[1] / theta_S0(25.0, tp),
    }
    assert offsets["nominal"] == pytest.approx(-0.0516, abs=5e-5)  # SPEC §8's "about -0.0516"
    for name, want in offsets.items():
        printed = float(re.search(rf"{name}: ([-0-9.]+) vs", job.report).group(1))
        assert abs(printed - want) <= HALF_UNIT, (name, printed, want)
    s0 = theta_S0(None, tp)
    assert s0 == pytest.approx(52.4, abs=0.05)  # SPEC §11's value
    printed = re.search(r"S\(0\) = ([0-9.]+) instead of the stated weights' ([0-9.]+)", job.report)
    assert abs(float(printed.group(1)) - R[1] * w[1] / 0.0357) <= 0.05 + 1e-9
    assert abs(float(printed.group(2)) - s0) <= 0.05 + 1e-9

    # SPEC §3: the critical gammas, the theta channel's in closed form, the x-v channel's from
    # the escape of S^-1's Riccati equation (tests/helpers.py, independent of jaxugv.ocp.robust)
    analytic = job.res["analytic"]
    theta_crit = theta_critical_gamma_closed_form(Q[2], R[1], P[2], tp)
    assert analytic["theta"] == pytest.approx(theta_crit, rel=1e-9)
    assert f"gamma > {theta_crit:.3f};" in job.report
    headings = np.asarray(analytic["theta_ref"])
    assert headings[0] == pytest.approx(math.pi / 6, abs=1e-12)  # the master's own reference
    xv = xv_critical_gammas(Q[0], Q[1], R[0], P[0], P[1], tp, headings)
    np.testing.assert_allclose(analytic["xv"], xv, rtol=1e-6)
    assert ", ".join(f"{g:.3f}" for g in xv) in job.report
    below = [g for g in job.cfg["thesis"]["gammas"] if g < min([theta_crit, *xv])]
    assert (
        "Below critical under the stated model: gamma = " + ", ".join(f"{g:g}" for g in below)
        in job.report
    )


def test_metrics_csv_columns_are_unique(job):
    assert len(job.header) == len(set(job.header)), job.header


@pytest.fixture
def finished_study(job):
    """The three calls (main, second, single) read back with their trajectories: metrics.csv,
    every figure and the report but for its wall times are the first run's."""
    without_times = lambda text: [ln for ln in text.splitlines() if not ln.startswith("Wall time")]

    def check(again):
        assert without_times((again / "report.md").read_text()) == without_times(job.report)

    files = ("metrics.csv", *sorted(job.pngs))
    rerun = lambda d: run_thesis(job.cfg, d)
    return Finished(job.out, files, rerun, TAKE_LANES, ("report.md",), check)


class TestResume(ResumeContract):
    pass
