"""``llampc reproduce --suite high-fidelity``: the grid and its listing, resume and the suite's outputs
(with a stand-in race), one tiny real race on the multibody plant, clear errors."""

import csv
import dataclasses
import functools
import json

import numpy as np
import pytest

from llampc.cli.main import main
from llampc.experiments import hifi_suite as hs
from llampc.experiments.highfidelity import race_settings
from llampc.experiments.runner import RaceResult, RaceSettings
from llampc.experiments.sweep import run_sweep
from llampc.tracks import load_track


def write_oval(path, straight=40.0, r=25.0, w=6.0, step=2.0):
    """A small full-size circuit CSV in TUM's columns: two straights and two half circles (237 m)."""
    n, m = int(straight / step), int(np.pi * r / step)
    a = np.pi * np.arange(m) / m
    xs = np.r_[-straight / 2 + step * np.arange(n), straight / 2 + r * np.sin(a),
               straight / 2 - step * np.arange(n), -straight / 2 - r * np.sin(a)]
    ys = np.r_[np.full(n, -r), -r * np.cos(a), np.full(n, r), r * np.cos(a)]
    np.savetxt(path, np.c_[xs, ys, np.full(xs.size, w), np.full(xs.size, w)], fmt="%.4f", delimiter=",",
               header="x_m,y_m,w_tr_right_m,w_tr_left_m")
    return path


@pytest.fixture
def circuits(tmp_path):
    d = tmp_path / "tum"
    d.mkdir()
    for name in ("Alpha", "Beta"):
        write_oval(d / f"{name}.csv")
    return d


def _listing(capsys, *args):
    assert main(["reproduce", "--suite", "high-fidelity", "--list", *args]) == 0
    return [line.split() for line in capsys.readouterr().out.splitlines()[:-1]]


def test_grid_listing_filters_and_settings(circuits, tmp_path, capsys):
    rows = _listing(capsys, "--tracks-dir", str(circuits), "--tracks", "Alpha,Beta", "--out", str(tmp_path / "o"))
    # LLA-MPC per seed; the Oracle and the nominal MPC, whose races the seed does not reach, once
    assert len(rows) == 2 * (hs.DEFAULT_RUNS + 2) and {r[0] for r in rows} == {"pending"}
    ids = [r[1] for r in rows]
    assert ids[0].startswith("Alpha-linear-decay-oracle-s0-L3-")
    assert any(i.startswith(f"Beta-linear-decay-lla5k-N5000-W25-s{hs.DEFAULT_RUNS - 1}-L3-") for i in ids)
    assert len(set(ids)) == len(ids)
    assert [i.rsplit("-", 2)[0] for i in ids if "-oracle-" in i] == ["Alpha-linear-decay-oracle-s0",
                                                                      "Beta-linear-decay-oracle-s0"]
    rows = _listing(capsys, "--tracks-dir", str(circuits), "--tracks", "Alpha", "--runs", "3", "--laps", "1",
                    "--bank-sizes", "500", "--only", "controller=lla", "--out", str(tmp_path / "o"))
    assert [r[1].rsplit("-", 1)[0] for r in rows] == [f"Alpha-linear-decay-lla500-N500-W25-s{k}-L1" for k in range(3)]
    # every run is the race of highfidelity.race_settings (only its non-default fields are kept)
    grid = hs.suite_grid({"Alpha": str(circuits / "Alpha.csv")}, range(1), laps=2, bank_size=300)
    assert [s.controller_key for s in grid] == ["oracle", "lla300", "nominal"]
    for spec in grid:
        want = dataclasses.asdict(race_settings(str(circuits / "Alpha.csv"), spec.controller, 0, 2, 300))
        got = dataclasses.asdict(RaceSettings(**spec.settings))
        if spec.controller != "lla":
            want.pop("bank_size"), want.pop("window"), got.pop("bank_size"), got.pop("window")
        assert got == want and got["plant"] == "commonroad-mb" and got["scenario"] == hs.SCENARIO
    # with observation noise the seed reaches every race: each controller runs per seed
    keys = [s.controller_key for s in hs.suite_grid({"Alpha": str(circuits / "Alpha.csv")}, range(2),
                                                    bank_size=300, overrides={"state_noise": [0.01] * 6})]
    assert sorted(keys) == sorted(["oracle", "lla300", "nominal"] * 2)
    assert [s.controller_key for s in hs.suite_grid({"Alpha": str(circuits / "Alpha.csv")}, range(2),
                                                    bank_size=300)] == ["oracle", "lla300", "lla300", "nominal"]


@pytest.mark.parametrize("args, words", [
    (["--tracks", "Gamma"], "'Gamma': Gamma.csv not found in"),
    (["--quick"], "--quick is an option of the paper suite"),
    (["--bank-sizes", "100,200"], "takes one bank size"),
    (["--runs", "0"], "must be >= 1"),
])
def test_bad_options_are_one_line_errors(circuits, capsys, args, words):
    assert main(["reproduce", "--suite", "high-fidelity", "--list", "--tracks-dir", str(circuits), "--tracks", "Alpha",
                 *args]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1


def test_without_the_tum_circuits_the_suite_stops_on_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LLAMPC_SHARED", str(tmp_path / "nothing"))
    assert main(["reproduce", "--suite", "high-fidelity", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "needs the TUM circuits" in err and "--tracks-dir" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_without_the_extra_the_suite_stops_on_one_line(circuits, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(__import__("sys").modules, "vehiclemodels", None)  # import fails
    rc = main(["reproduce", "--suite", "high-fidelity", "--tracks-dir", str(circuits), "--tracks", "Alpha", "--out",
               str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "pip install 'llampc[highfidelity]'" in err and len(err.splitlines()) == 1


# -- a stand-in race: the suite's outputs, resume, the report section ------------------------------
MU_OFFSET = 0.05
T_CHANGE = 4.0


def fake_race(spec):
    """The car on the centre line at 20 m/s for 10 s; the plant's mu falls from ``T_CHANGE`` on and
    the estimate sits ``MU_OFFSET`` above it (LLA-MPC) or stays at the start value (nominal)."""
    track = load_track(spec.settings["track"])
    t = np.arange(1, 501) * 0.02
    s = 20.0 * t
    xy = np.asarray(track.interpolate(s % track.length)[0])
    mu_true = np.where(t < T_CHANGE, 1.0, np.maximum(0.6, 1.0 - 0.1 * (t - T_CHANGE)))
    mu_est = {"oracle": mu_true, "nominal": np.ones_like(t)}.get(spec.controller, mu_true + MU_OFFSET)
    trace = dict(t=t, x=xy[:, 0], y=xy[:, 1], vx=np.full_like(t, 20.0), vy=np.zeros_like(t), mu_true=mu_true,
                 mu_est=mu_est, on_track=np.ones(t.size, bool), lap=np.floor(s / track.length), s=s,
                 v_ref=np.full_like(t, 20.0))
    laps = [track.length / 20.0] * int(s[-1] // track.length)
    summary = dict(track=track.name, controller=spec.controller, scenario=spec.scenario, seed=spec.seed,
                   laps_target=spec.settings["laps"], lap_times_s=laps, race_time_s=sum(laps), end_reason="time_limit",
                   violation_time_s=0.0, mean_deviation_m=0.1, step_time_ms={"median": 1.0, "p99": 2.0},
                   wall_time_s=0.5)
    return RaceResult(summary, trace, track, None)


def test_suite_outputs_resume_and_report_section(circuits, tmp_path):
    out = tmp_path / "results"
    out.mkdir()
    (out / "report.html").write_text("<html><body><h1>paper report</h1></body></html>")
    grid = hs.suite_grid({"Alpha": str(circuits / "Alpha.csv")}, range(1), laps=3, bank_size=100)
    folder = hs.suite_folder(out)
    fn = functools.partial(hs.suite_run, out=str(folder), race_fn=fake_race)
    outcome = run_sweep(grid, folder, run_fn=fn, progress=False)
    assert len(outcome.ran) == 3 and not outcome.failed
    run = folder / "runs" / grid[1].run_id  # LLA-MPC
    assert sorted(p.name for p in run.iterdir()) == ["metrics.json", "mu.png", "summary.json", "trace.csv",
                                                     "trajectory.png"]
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["mu_err_after_2s"] == pytest.approx(MU_OFFSET)
    with open(run / "trace.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 500 // hs.TRACE_EVERY + 1 and set(rows[0]) == set(hs.TRACE_KEEP)
    # resume: a finished run is not raced again, unless --rerun
    assert run_sweep(grid, folder, run_fn=fn, progress=False).skipped == [s.run_id for s in grid]
    assert len(run_sweep(grid[:1], folder, run_fn=fn, progress=False, rerun=True).ran) == 1
    paths = hs.write_suite_report(grid, out, command=["llampc", "reproduce", "--suite", "high-fidelity"])
    table = paths.table_md.read_text()
    nominal = next(line for line in table.splitlines() if line.startswith("| Alpha | nominal | 0/1 |"))
    assert "| 0.000 |" in nominal  # no time off track
    lla = next(line for line in table.splitlines() if line.startswith("| Alpha | lla100 |"))
    assert f"| {MU_OFFSET:.3f} |" in lla
    assert sorted(p.name for p in paths.figures) == ["mu_Alpha.png", "trajectories_Alpha.png"]
    with open(paths.results_csv) as f:
        assert len(list(csv.DictReader(f))) == 3
    page = (out / "report.html").read_text()
    assert "<h1>paper report</h1>" in page and page.count("id='high-fidelity'") == 1
    hs.write_suite_report(grid, out, figures=False)  # the section is replaced, not added again
    page = (out / "report.html").read_text()
    assert page.count("id='high-fidelity'") == 1 and "mu_Alpha.png" not in page
    # the paper suite's report keeps the section when it rebuilds report.html
    from llampc.experiments.report import write_report

    write_report([], out, figures=False, gif=False)
    page = (out / "report.html").read_text()
    assert "No runs of the paper grid" in page and page.count("id='high-fidelity'") == 1
    assert page.index("id='high-fidelity'") < page.index("</body>")


def test_one_tiny_real_race_on_the_multibody_plant(circuits, tmp_path, capsys):
    pytest.importorskip("vehiclemodels")
    out = tmp_path / "o"
    args = ["reproduce", "--suite", "high-fidelity", "--tracks-dir", str(circuits), "--tracks", "Alpha",
            "--runs", "1", "--laps", "1", "--max-time", "2", "--only", "controller=nominal", "--workers", "1",
            "--out", str(out)]
    assert main(args) == 0, capsys.readouterr().err
    run, = (out / "high-fidelity" / "runs").iterdir()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["settings"]["plant"] == "commonroad-mb" and summary["controller"] == "nominal"
    assert summary["sim_time_s"] == pytest.approx(2.0, abs=0.021) and summary["violation_time_s"] == 0.0
    for name in ("mu.png", "trajectory.png", "metrics.json"):
        assert (run / name).is_file()
    assert (out / "report.html").is_file() and (out / "high-fidelity" / "figures" / "mu_Alpha.png").is_file()
    assert main(args) == 0
    assert "0 runs now (0 done, 0 failed), 1 already done" in capsys.readouterr().err
