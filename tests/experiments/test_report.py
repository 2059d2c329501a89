"""Reports from known fake results: tables (means, stds, paper values, ratios), results.csv
flattening, figures, the self-contained HTML page, the manifest."""

import base64
import csv
import json
import re
from types import SimpleNamespace

import numpy as np
import pytest

from llampc.experiments import report as rp
from llampc.experiments import sweep as sw
from llampc.experiments.paper import paper_table, paper_value
from llampc.experiments.runner import TRACE_COLUMNS

# Known lap times per (controller, seed) on ETHZ, experiment 1; apacrace seed 2 stops after 2 laps.
LAPS = {
    ("oracle", 0): [7.0, 7.2, 7.4], ("oracle", 1): [7.2, 7.4, 7.6], ("oracle", 2): [7.4, 7.6, 7.8],
    ("lla20k", 0): [7.7, 7.5, 8.0], ("lla20k", 1): [7.9, 7.6, 8.1], ("lla20k", 2): [8.4, 7.7, 8.3],
    ("apacrace", 0): [8.5, 7.6, 8.0], ("apacrace", 1): [8.6, 7.7, 8.2], ("apacrace", 2): [8.7, 7.8],
}
VIOL = {0: 0.5, 1: 0.7, 2: 1.5}
STEP_MS = {"oracle": 20.0, "lla20k": 30.0, "apacrace": 60.0}


def known_race(spec):
    laps = LAPS[(spec.controller_key, spec.seed)]
    n = 60
    t = np.arange(1, n + 1) * 0.02
    trace = {k: np.zeros(n) for k in TRACE_COLUMNS}
    trace.update(t=t, x=np.cos(t), y=np.sin(t), vx=1.0 + 0.2 * np.sin(t), mu_true=1.0 - 0.02 * t,
                 mu_est=1.0 - 0.019 * t, on_track=np.ones(n, bool), lap=np.zeros(n))
    return SimpleNamespace(trace=trace, summary={
        "track": spec.track, "controller": spec.controller, "lap_times_s": laps, "laps_target": 3,
        "laps_completed": len(laps), "violation_time_s": VIOL[spec.seed], "mean_deviation_m": 0.01 * (spec.seed + 1),
        "step_time_ms": {"median": STEP_MS[spec.controller_key] - 1, "mean": STEP_MS[spec.controller_key],
                         "p99": 99.0}, "mpc_cost_mean": 10.0 + spec.seed, "settings": spec.settings})


def grid():
    ctrls = [c for c in sw.paper_controllers() if c.key in ("oracle", "lla20k", "apacrace")]
    return sw.paper_grid({"ethz": "oval"}, seeds=range(3), experiments=(1,), controllers=ctrls)


@pytest.fixture
def records(tmp_path):
    g = grid()
    sw.run_sweep(g, tmp_path, run_fn=known_race)
    return rp.load_runs(g, tmp_path), tmp_path


def test_tables_are_the_hand_computed_means_and_stds_with_paper_values(records):
    recs, _ = records
    (t,) = rp.compute_tables(recs)
    assert t.track == "ethz" and t.controllers == ["oracle", "lla20k", "apacrace"]
    lap1 = t.rows[(1, "lap1_s")]
    assert lap1["lla20k"].mean == pytest.approx(8.0)                      # (7.7 + 7.9 + 8.4) / 3
    assert lap1["lla20k"].std == pytest.approx(np.sqrt((0.09 + 0.01 + 0.16) / 2))  # sample std
    assert lap1["oracle"].mean == pytest.approx(7.2) and lap1["oracle"].std == pytest.approx(0.2)
    assert lap1["lla20k"].ratio == pytest.approx(8.0 / 7.2)
    assert lap1["lla20k"].paper == 7.76 and lap1["oracle"].paper == 7.68 and lap1["apacrace"].paper == 8.54
    assert lap1["lla20k"].paper_ratio == pytest.approx(7.76 / 7.68)
    lap3 = t.rows[(1, "lap3_s")]["apacrace"]  # seed 2 did not finish lap 3
    assert (lap3.n, lap3.n_runs) == (2, 3) and lap3.mean == pytest.approx(8.1)
    viol = t.rows[(1, "violation_s")]
    assert viol["oracle"].mean == pytest.approx(0.9) and viol["oracle"].std == pytest.approx(np.std([0.5, 0.7, 1.5], ddof=1))
    assert viol["apacrace"].n == 2 and viol["apacrace"].mean == pytest.approx(0.6)  # finished runs only
    assert viol["lla20k"].paper == 0.78
    dev = t.rows[(1, "mean_deviation_m")]["lla20k"]
    assert dev.mean == pytest.approx(0.02) and dev.paper == 0.04
    comp = t.rows[("all", "avg_compute_time_s")]
    assert comp["apacrace"].mean == pytest.approx(0.06) and comp["apacrace"].std == pytest.approx(0.0)
    assert comp["apacrace"].paper == 0.06 and comp["lla20k"].ratio == pytest.approx(1.5)
    assert list(t.rows) == [(1, m) for m in ("lap1_s", "lap2_s", "lap3_s", "violation_s", "mean_deviation_m")] \
        + [("all", "avg_compute_time_s")]


def test_markdown_and_csv_tables_carry_ours_beside_the_paper(records):
    recs, out = records
    tables = rp.compute_tables(recs)
    md = rp.tables_markdown(tables)
    assert "| Lap 1 time [s] | 7.20 ± 0.20 (paper 7.68) | 8.00 ± 0.36 (paper 7.76) | 1.111 (paper 1.010) |" in md
    assert "8.10 ± 0.14 (n=2/3) (paper 7.96)" in md  # apacrace lap 3
    assert "LLA-MPC N=20K / Oracle" in md and "**Experiment 1**" in md
    rp.write_csv(out / "t.csv", rp.tables_columns(tables))
    with open(out / "t.csv") as f:
        rows = list(csv.DictReader(f))
    r = next(r for r in rows if r["metric"] == "lap1_s")
    assert float(r["lla20k_mean"]) == pytest.approx(8.0) and float(r["lla20k_paper"]) == 7.76
    assert float(r["lla20k_ratio_oracle"]) == pytest.approx(8.0 / 7.2) and r["lla20k_n"] == "3"
    assert float(r["oracle_std"]) == pytest.approx(0.2)


def test_cells_without_values():
    dnf = rp.Cell(None, None, 0, 10, None, paper_has_column=True)
    assert rp.format_cell(dnf, "lap2_s") == "× (n=0/10) (paper ×)"
    one = rp.Cell(7.123, None, 1, 1, None)
    assert rp.format_cell(one, "lap1_s") == "7.12 (paper –)"
    # the paper's "x" cells: APACRace on ETHZ, experiment 3, lap 2
    assert paper_value("ethz", 3, "lap2_s", "apacrace") is None and paper_value("ethz", 3, "lap1_s", "apacrace") == 12.98
    assert paper_value("ethz", 1, "lap1_s", "nominal") is None and paper_value("oval", 1, "lap1_s", "oracle") is None


def test_packaged_paper_numbers_equal_the_shared_copy(ethz_csv):
    shared = ethz_csv.parents[1]  # the shared/ folder (the fixture skips, or fails in CI, without it)
    with open(shared / "paper" / "paper_tables.csv") as f:
        rows = list(csv.DictReader(f))
    n = 0
    for r in rows:
        exp = int(r["experiment"]) if r["experiment"].isdigit() else r["experiment"]
        for col in ("oracle", "lla_20k", "lla_10k", "apacrace"):
            got = paper_table().get((r["track"], exp, r["metric"], col))
            assert got == (float(r[col]) if r[col] else None)
            n += got is not None
    assert n == len(paper_table()) == 124


def test_flatten():
    flat = rp.flatten({"a": 1, "step_time_ms": {"median": 2.0, "deep": {"x": None}}, "lap_times_s": [7.1, 7.2],
                       "empty": [], "mixed": [{"k": 1}]})
    assert flat == {"a": 1, "step_time_ms.median": 2.0, "step_time_ms.deep.x": None, "lap_times_s.1": 7.1,
                    "lap_times_s.2": 7.2, "empty": "", "mixed": '[{"k": 1}]'}


def test_results_csv_has_one_flat_row_per_run(records, tmp_path):
    recs, out = records
    g = grid()
    failing = sw.paper_grid({"ethz": "oval"}, seeds=[7], experiments=(2,), controllers=sw.paper_controllers()[:1])

    def boom(spec):
        raise ValueError("no grip")

    sw.run_sweep(failing, out, run_fn=boom)
    missing = sw.paper_grid({"ethz": "oval"}, seeds=[8], experiments=(3,), controllers=sw.paper_controllers()[:1])
    rp.write_results_csv(out / "results.csv", rp.load_runs(g + failing + missing, out))
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(g) + 2
    by_id = {r["run_id"]: r for r in rows}
    spec = g[4]  # lla20k seed 1
    r = by_id[spec.run_id]
    assert r["status"] == "done" and r["controller_key"] == "lla20k" and r["seed"] == "1"
    assert float(r["step_time_ms.median"]) == 29.0 and float(r["step_time_ms.p99"]) == 99.0
    assert [float(r[f"lap_times_s.{k}"]) for k in (1, 2, 3)] == [7.9, 7.6, 8.1]
    assert r["settings.bank_size"] == "20000" and r["bank_size"] == "20000"
    f = by_id[failing[0].run_id]
    assert f["status"] == "failed" and f["error"] == "ValueError: no grip" and f["step_time_ms.median"] == ""
    assert by_id[missing[0].run_id]["status"] == "missing"
    apac2 = next(r for r in rows if r["controller_key"] == "apacrace" and r["seed"] == "2")
    assert apac2["lap_times_s.3"] == ""  # union of columns, empty where a run has none


def test_sweep_points_are_means_over_seeds(tmp_path):
    g = sw.sweep_n_grid(("ethz", "oval"), range(3), (10, 1000))
    sw.run_sweep(g, tmp_path, run_fn=lambda s: SimpleNamespace(
        trace={"t": np.arange(3.0)},
        summary={"mpc_cost_mean": 100.0 / np.log10(s.bank_size) + s.seed}))
    pts = rp.sweep_points(rp.load_runs(g, tmp_path), "sweep-n", "N")
    assert [p[0] for p in pts] == [10, 1000]
    assert pts[0][1] == pytest.approx(101.0) and pts[1][1] == pytest.approx(100 / 3 + 1) and pts[0][2] == pytest.approx(1.0)
    assert pts[0][3] == 3


def test_write_report_is_complete_and_self_contained(records):
    recs, out = records
    g = grid()
    paths = rp.write_report(g, out, gif_frames=4, command=["llampc", "reproduce", "--quick"])
    names = {p.name for p in paths.figures}
    assert {"mu_ethz.png", "trajectories_ethz_exp1.png", "race.gif"} <= names
    gif = (out / "figures" / "race.gif").read_bytes()
    assert gif[:6] in (b"GIF87a", b"GIF89a")
    from PIL import Image

    with Image.open(out / "figures" / "race.gif") as im:
        assert im.n_frames == 4
    page = paths.report_html.read_text()
    srcs = re.findall(r'src="([^"]*)"', page)
    assert len(srcs) == len(paths.figures) and all(s.startswith("data:image/") for s in srcs)
    assert "href=" not in page and "<script" not in page  # nothing to fetch
    png = base64.b64decode(srcs[0].split(",", 1)[1])
    assert png[:4] == b"\x89PNG"
    assert "8.00 ± 0.36 (paper 7.76)" in page
    man = json.loads(paths.manifest_json.read_text())
    assert man["command"] == "llampc reproduce --quick" and man["llampc_version"]
    assert man["counts"] == {"done": 9, "failed": 0, "missing": 0} and len(man["grid"]) == 9
    assert man["grid"][0]["run_id"] == g[0].run_id and re.match(r"\d{4}-\d\d-\d\dT", man["date"])
    assert (out / "tables.md").read_text().startswith("# Results beside the paper")
    # no figures: nothing drawn, the rest still written
    paths = rp.write_report(g, out / "again", figures=False)
    assert paths.figures == [] and paths.report_html.is_file() and (out / "again" / "results.csv").is_file()


def test_headline_opens_the_report_with_flying_laps_off_track_and_compute(records):
    recs, out = records
    rows = dict(rp.headline_rows(rp.compute_tables(recs)))
    # flying lap = lap 2 of experiment 1: oracle (7.2 + 7.4 + 7.6) / 3 = 7.4, paper 7.50
    assert rows["ethz: flying lap (exp. 1, lap 2) [s]"][0] == "7.40 ± 0.20 (paper 7.50)"
    # off track: only experiment 1 here; lla20k finished 3/3, mean (0.5 + 0.7 + 1.5) / 3
    assert rows["ethz: time off track, 3 laps [s] (range over experiments)"][1] == "0.90 (paper 0.78)"
    assert rows["ethz: compute time per step [ms]"] == ["20.0 (paper 20)", "30.0 (paper 30)", "60.0 (paper 60)"]
    paths = rp.write_report(grid(), out, figures=False)
    page = paths.report_html.read_text()
    assert page.index("At a glance") < page.index("Tables (ours beside the paper")
    assert "7.40 ± 0.20 (paper 7.50)" in page.split("Tables (ours")[0]
    md = paths.tables_md.read_text()
    assert md.index("## At a glance") < md.index("## ethz")


@pytest.mark.parametrize("argv", [["/abs/path/src/llampc/cli/main.py", "reproduce", "--out", "d d"],
                                  ["/venv/bin/llampc", "reproduce", "--out", "d d"]])
def test_manifest_command_is_rerunnable_and_fingerprint_recorded(argv, records):
    assert rp.rerunnable_command(argv) == "llampc reproduce --out 'd d'"
    recs, _ = records
    man = rp.manifest(grid(), recs, command=argv)
    assert man["command"].startswith("llampc reproduce")
    fp = man["fingerprint"]
    assert set(fp["packages"]) == {"numpy", "scipy", "casadi", "osqp"}
    import numpy
    assert fp["packages"]["numpy"] == numpy.__version__
    assert fp["isa"] and "compiled" in fp["bank_kernel"]


def prior_race(spec):
    """A race of the honest-prior sweeps with known errors: fixed bank 0.3 before and 0.2 after the drop
    (at 3 s), fit 0.01 / 0.02; laps 1 % (fixed) and 2 % x seed (fit) slower than the Oracle's in lap 1; the
    fixed bank at N = 100 does not finish."""
    t = np.arange(1, 301) * 0.02
    true = np.where(t < 3.0, 1.0, 0.5)
    key = spec.controller_key
    fixed, orc = key.endswith("-prior-fixed"), key == "oracle"
    err = 0.0 if orc else np.where(t < 3.0, 0.3, 0.2) if fixed else np.where(t < 3.0, 0.01, 0.02)
    laps = [8.0, 7.0, 7.0] if orc else [8.0 * (1.01 if fixed else 1 + 0.02 * spec.seed), 7.0, 6.9]
    if fixed and spec.bank_size == 100:
        laps = laps[:1]
    return SimpleNamespace(trace={"t": t, "mu_true": true, "mu_est": true + err}, summary={
        "lap_times_s": laps, "laps_target": 3, "violation_time_s": 0.1 * spec.seed})


def test_prior_sweep_rows_tables_and_figures(tmp_path):
    g = sw.prior_sweep_grid(("ethz", "oval"), range(2), ns=(100, 20000), ws=(3, 10))
    sw.run_sweep(g, tmp_path, run_fn=prior_race)
    recs = rp.load_runs(g, tmp_path)
    rows = rp.prior_sweep_rows(recs, "sweep-prior-n")
    assert [r["N"] for r in rows] == [100, 20000]
    r = rows[1]
    assert r["fixed_n"] == r["fit_n"] == 2 and r["fixed_dnf"] == 0
    # err2: from 2 s (0.3 until 3 s, then 0.2); errD: from 0.5 s after the drop
    n2, n3 = np.sum((np.arange(1, 301) * 0.02 >= 2.0) & (np.arange(1, 301) * 0.02 < 3.0)), np.sum(np.arange(1, 301) * 0.02 >= 3.0)
    assert r["fixed_err2"] == pytest.approx((0.3 * n2 + 0.2 * n3) / (n2 + n3))
    assert r["fixed_errD"] == pytest.approx(0.2) and r["fit_errD"] == pytest.approx(0.02)
    assert r["fixed_lap_pct"] == pytest.approx(1.0) and r["fit_lap_pct"] == pytest.approx(1.0)  # seeds 0, 1: 0 and 2 %
    assert r["fit_lap_pct_max"] == pytest.approx(2.0) and r["fit_off_max"] == pytest.approx(0.1)
    assert rows[0]["fixed_dnf"] == 2 and np.isnan(rows[0]["fixed_lap_pct"])
    md = rp.prior_sweep_markdown(recs)
    assert "against N" in md and "against W" in md and "(2/2 did not finish)" in md
    e2 = r["fixed_err2"]
    assert f"| 20000 | {e2:.3f} [{e2:.3f}] | 0.200 [0.200] | +1.00 [+1.00] | 0.05 [0.10] |" in md
    paths = rp.write_report(g, tmp_path, gif=False, command=["llampc", "reproduce", "--sweep-prior"])
    assert {"prior_vs_N.png", "prior_vs_W.png"} <= {p.name for p in paths.figures}
    assert (tmp_path / "prior_sweep.md").read_text() == md
    assert "honest prior" in paths.report_html.read_text()
