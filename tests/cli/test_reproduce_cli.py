"""``llampc reproduce``: a tiny real race end to end, resume, the grid of the options, clear errors."""

import csv
import json
import sys
from pathlib import Path

import pytest

from llampc.cli.main import build_parser, main
from llampc.cli.reproduce import build_grid, resolve_tracks
from llampc.experiments import sweep as sw

TINY = ["reproduce", "--quick", "--tracks", "oval", "--laps", "1", "--bank-sizes", "50", "--max-time", "1.5",
        "--workers", "1", "--gif-frames", "3"]


def test_quick_only_tiny_real_race_finishes_and_resumes(tmp_path, capsys):
    out = tmp_path / "res"
    rc = main(TINY + ["--only", "controller=lla50,experiment=2", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    runs = list((out / "runs").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith("oval-paper-exp2-lla50-N50-W10-s0-L1-")
    summary = json.loads((runs[0] / "summary.json").read_text())
    assert summary["controller"] == "lla" and summary["bank_size"] == 50 and summary["scenario"] == "paper-exp2"
    assert summary["sim_time_s"] == pytest.approx(1.5, abs=0.021) or summary["end_reason"] == "laps_completed"
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and rows[0]["status"] == "done" and float(rows[0]["step_time_ms.median"]) > 0
    for name in ("tables.md", "tables.csv", "report.html", "manifest.json", "figures/race.gif",
                 "figures/mu_oval.png", "figures/trajectories_oval_exp2.png"):
        assert (out / name).is_file(), name
    man = json.loads((out / "manifest.json").read_text())
    assert man["quick"] is True and man["arguments"]["only"] == "['controller=lla50,experiment=2']"
    mtime = (runs[0] / "summary.json").stat().st_mtime_ns
    # the same command again: nothing to run
    assert main(TINY + ["--only", "controller=lla50,experiment=2", "--out", str(out), "--no-figures"]) == 0
    assert "0 runs now (0 done, 0 failed), 1 already done" in capsys.readouterr().err
    assert (runs[0] / "summary.json").stat().st_mtime_ns == mtime
    (out / "tables.md").unlink()
    assert main(TINY + ["--only", "controller=lla50,experiment=2", "--out", str(out), "--report-only",
                        "--no-figures"]) == 0
    assert "runs now" not in capsys.readouterr().err and (out / "tables.md").is_file()


def test_list_shows_the_grid_and_status(tmp_path, capsys):
    assert main(TINY + ["--list", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1] == "9 runs"  # 3 experiments x (oracle, lla50, apacrace)
    assert all(line.startswith("pending ") for line in lines[:-1])


def _args(*argv):
    return build_parser().parse_args(["reproduce", *argv])


def test_default_grid_is_the_papers(ethz_csv):
    tracks_dir = str(ethz_csv.parent)
    grid = build_grid(_args("--tracks-dir", tracks_dir))
    assert len(grid) == 2 * 3 * 8 * 10
    assert {s.track for s in grid} == {"ethz", "ethzmobil"}
    assert {s.controller_key for s in grid} == {"oracle", "lla20k", "lla10k", "apacrace", "nominal", "lla20k-prior",
                                                "oracle-mc", "lla20k-mc"}  # the paper's method beside ours
    prior = [s for s in grid if s.controller_key == "lla20k-prior"]
    assert all(s.tables["bank"]["prior"] == "paper" and s.tables["refine"]["enabled"] for s in prior)
    mc = [s for s in grid if s.controller_key.endswith("-mc")]
    assert all(s.tables["planner"]["reference"] == "min-curvature" for s in mc)
    assert {s.seed for s in grid} == set(range(10)) and {s.settings["laps"] for s in grid} == {3}
    assert Path(grid[0].settings["track"]) == ethz_csv.resolve()
    quick = build_grid(_args("--tracks-dir", tracks_dir, "--quick"))
    assert len(quick) == 2 * 3 * 3 and {s.seed for s in quick} == {0}
    sweeps = build_grid(_args("--tracks-dir", tracks_dir, "--runs", "2", "--sweep-n", "--sweep-w"))
    n = [s for s in sweeps if s.group == "sweep-n"]
    w = [s for s in sweeps if s.group == "sweep-w"]
    assert len(n) == 12 * 2 and len(w) == 12 * 2
    assert {s.track for s in n + w} == {"ethz"} and {s.scenario for s in n + w} == {"paper-exp1"}
    prior = [s for s in build_grid(_args("--tracks-dir", tracks_dir, "--runs", "2", "--sweep-prior"))
             if s.group.startswith("sweep-prior")]
    lla = [s for s in prior if s.controller == "lla"]
    assert {s.seed for s in lla} == {0, 1} and {s.scenario for s in prior} == {"paper-exp2"}
    assert {s.bank_size for s in lla} == set(sw.PRIOR_SWEEP_N_VALUES)
    assert len(lla) == 2 * (2 * (len(sw.PRIOR_SWEEP_N_VALUES) - 1) + 1 + 2 * len(sw.PRIOR_SWEEP_W_VALUES))


def test_tracks_dir_default_is_shared_beside_the_checkout(ethz_csv, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # ../shared from here does not exist: falls back to the repository root
    tracks = resolve_tracks(["ethz", "ethzmobil"], None)
    assert Path(tracks["ethz"]).resolve() == ethz_csv.resolve()


def test_missing_tracks_are_clear_errors(tmp_path, capsys):
    rc = main(["reproduce", "--tracks-dir", str(tmp_path / "nowhere"), "--out", str(tmp_path)])
    assert rc == 2 and "--tracks-dir" in capsys.readouterr().err
    rc = main(["reproduce", "--tracks-dir", str(tmp_path), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "ethz.csv not found in" in err and "--tracks-dir" in err and "\n" not in err.strip()


def test_bad_options_exit_2(tmp_path, capsys, monkeypatch):
    assert main(TINY + ["--only", "controler=oracle", "--out", str(tmp_path)]) == 2
    assert "did you mean 'controller'" in capsys.readouterr().err
    assert main(TINY + ["--only", "controller=lla20k", "--out", str(tmp_path)]) == 2
    assert "matches no run" in capsys.readouterr().err
    assert main(TINY + ["--bank-sizes", "20k", "--out", str(tmp_path)]) == 2
    assert "--bank-sizes" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(TINY + ["--backend", "ray", "--only", "controller=oracle,experiment=1", "--out", str(tmp_path)]) == 2
    assert "pip install" in capsys.readouterr().err


def test_sweep_prior_is_an_option_of_the_paper_suite_only(tmp_path, capsys):
    assert main(["reproduce", "--suite", "high-fidelity", "--list", "--tracks-dir", str(tmp_path), "--sweep-prior"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--sweep-prior is an option of the paper suite" in err and len(err.splitlines()) == 1
