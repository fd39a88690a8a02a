"""The main job end to end on a short horizon: every table and figure of the report is there."""

from conftest import ROOT
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import jaxugv
from experiments.results import read_csv
from experiments.thesis import run_thesis


def test_thesis_job_writes_report_tables_figures_and_metrics(tmp_path):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose(config_name="thesis"), resolve=True)
    cfg.pop("hydra", None)
    cfg["t_stop"] = 0.5  # structure, not numbers: the 40 s run is the main job itself
    cfg["thesis"]["critical_refine"] = 2
    res = run_thesis(cfg, tmp_path)
    report = (tmp_path / "report.md").read_text()
    for k in range(1, 13):
        assert f"Table 3.{k}:" in report, k
    assert "Critical gamma" in report and "Steady-state offsets" in report
    pngs = {p.name for p in tmp_path.glob("*.png")}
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
        assert any(n.startswith(prefix) for n in pngs), prefix
    rows = read_csv(tmp_path / "metrics.csv")
    studies = {r["study"] for r in rows}
    assert {"single", "formation", "reformation", "robust", "apf"} <= studies
    n_apf = (
        len(cfg["thesis"]["apf_gammas"])
        * len(cfg["thesis"]["apf_radii"])
        * len(cfg["thesis"]["apf_intensities"])
    )
    assert sum(r["study"] == "apf" for r in rows) == 6 * n_apf
    assert abs(res["analytic"]["theta"] - 4.12) < 0.01  # SPEC §3, theta channel
    assert res["resumed"] == {"main": 0, "second": 0, "single": 0}
    loaded = jaxugv.load(tmp_path)  # every call merged into the run dir's results.npz
    assert loaded.n_points == len({(r["study"], r["point"]) for r in rows})
    assert loaded.select(study="single").agent_counts.tolist() == [1]

    # rerun in the same directory (as after an interruption): every chunk is read back, with
    # its trajectories, and the tables are the same
    (tmp_path / "report.md").unlink()
    again = run_thesis(cfg, tmp_path)
    assert again["resumed"] == {"main": 1, "second": 1, "single": 1}
    assert read_csv(tmp_path / "metrics.csv") == rows
    assert "Table 3.12:" in (tmp_path / "report.md").read_text()
