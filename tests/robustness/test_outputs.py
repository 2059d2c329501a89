"""Outputs under interruption: every file complete or absent; a stopped race keeps its partial trace
with ``partial: true`` and ``end_reason`` ``"interrupted"`` / ``"error: ..."`` (Ctrl-C: exit 130)."""

import dataclasses
import json

import numpy as np
import pytest

from llampc import fileio
from llampc.control.controllers import MPCController
from llampc.errors import LlampcInputError
from llampc.experiments import outputs
from llampc.experiments.outputs import read_csv, write_json
from llampc.experiments.plots import PLOT_FILES
from llampc.experiments.runner import (
    RaceFailed,
    RaceInterrupted,
    RaceSettings,
    run_race,
    write_outputs,
)

ARGS = ["race", "--track", "oval", "--controller", "nominal", "--scenario", "constant", "--laps", "1",
        "--no-plots"]


def stop_after(monkeypatch, n, exc):
    """Make the controller raise ``exc`` at its ``n``-th step (0-based)."""
    original = MPCController.step
    count = {"k": 0}

    def step(self, obs):
        if count["k"] == n:
            raise exc
        count["k"] += 1
        return original(self, obs)

    monkeypatch.setattr(MPCController, "step", step)


def leftovers(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".") or p.suffix == ".tmp"]


def test_ctrl_c_mid_race_keeps_a_partial_trace_and_exits_130(cli, tmp_path, monkeypatch):
    stop_after(monkeypatch, 40, KeyboardInterrupt())
    out = tmp_path / "run"
    rc, _, err = cli(*ARGS, "--out", out)
    assert rc == 130 and "interrupted" in err and "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["partial"] is True and s["end_reason"] == "interrupted"
    tr = read_csv(out / "trace.csv")
    assert len(tr["t"]) == 40 == round(s["sim_time_s"] / 0.02)
    np.testing.assert_allclose(tr["t"], 0.02 * np.arange(1, 41))
    assert leftovers(out) == []


def test_controller_exception_keeps_a_partial_trace_and_the_error(cli, tmp_path, monkeypatch):
    stop_after(monkeypatch, 25, RuntimeError("boom"))
    out = tmp_path / "run"
    with pytest.raises(RaceFailed) as info:
        cli(*ARGS, "--out", out)
    assert isinstance(info.value.__cause__, RuntimeError)   # the bug is re-raised with its traceback
    s = json.loads((out / "summary.json").read_text())
    assert s["partial"] is True and s["end_reason"] == "error: RuntimeError: boom"
    assert len(read_csv(out / "trace.csv")["t"]) == 25
    assert leftovers(out) == []


def test_run_race_api_carries_the_partial_result(monkeypatch):
    stop_after(monkeypatch, 0, KeyboardInterrupt())
    with pytest.raises(RaceInterrupted) as info:
        run_race(RaceSettings(track="oval", controller="nominal", scenario="constant", laps=1))
    assert isinstance(info.value, KeyboardInterrupt)
    r = info.value.result
    assert r.summary["partial"] and r.summary["laps_completed"] == 0 and len(r.trace["t"]) == 0
    json.dumps(outputs._jsonable(r.summary))                 # an empty race still has a valid summary


def test_completed_race_is_not_partial(tmp_path):
    r = run_race(RaceSettings(track="oval", controller="nominal", scenario="constant", max_time=0.2))
    assert r.summary["partial"] is False and r.summary["end_reason"] == "time_limit"


def test_interrupted_write_leaves_the_old_file_or_none(tmp_path, monkeypatch):
    p = tmp_path / "summary.json"
    write_json(p, {"a": 1})

    def boom(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(fileio.os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        write_json(p, {"a": 2, "b": [float("nan")] * 1000})
    assert json.loads(p.read_text()) == {"a": 1}             # the old complete file
    with pytest.raises(KeyboardInterrupt):
        write_json(tmp_path / "new.json", {"a": 2})
    assert not (tmp_path / "new.json").exists()              # or none
    assert leftovers(tmp_path) == []


def short_race():
    return run_race(RaceSettings(track="oval", controller="nominal", scenario="constant", max_time=0.2))


def test_outputs_interrupted_midway_keep_the_previous_run(tmp_path, monkeypatch):
    r = short_race()
    out = write_outputs(r, tmp_path / "run", plots=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"summary.json", "trace.csv"}
    r2 = dataclasses.replace(r, summary=dict(r.summary, seed=99))

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("llampc.experiments.runner.write_json", boom)   # after the new trace is written
    with pytest.raises(KeyboardInterrupt):
        write_outputs(r2, out, plots=False)
    # the previous run, untouched: its summary still describes the trace beside it
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert json.loads((out / "summary.json").read_text())["seed"] == 0
    assert leftovers(out) == [] and leftovers(tmp_path) == []


def test_rerun_replaces_the_whole_run_folder(tmp_path):
    r = short_race()
    out = write_outputs(r, tmp_path / "run", plots=True)
    assert sorted(p.name for p in out.iterdir()) == sorted(["summary.json", "trace.csv", *PLOT_FILES])
    write_outputs(dataclasses.replace(r, summary=dict(r.summary, seed=7)), out, plots=False)
    assert sorted(p.name for p in out.iterdir()) == ["summary.json", "trace.csv"]   # no stale plots
    assert json.loads((out / "summary.json").read_text())["seed"] == 7
    assert leftovers(tmp_path) == []
    (tmp_path / "ref").mkdir()
    assert out.stat().st_mode == (tmp_path / "ref").stat().st_mode               # a usual folder mode


def test_a_folder_with_other_files_is_refused_not_replaced(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(LlampcInputError, match="notes.txt"):
        write_outputs(short_race(), out, plots=False)
    assert [p.name for p in out.iterdir()] == ["notes.txt"] and leftovers(tmp_path) == []


def test_interrupted_rerun_into_a_run_folder_leaves_only_the_partial_run(cli, tmp_path, monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    for name in ("summary.json", "trace.csv", *PLOT_FILES):                # a previous complete run
        (out / name).write_text("old")
    stop_after(monkeypatch, 30, KeyboardInterrupt())
    rc, _, err = cli(*ARGS, "--out", out)
    assert rc == 130 and f"partial results (interrupted) in {out}/" in err
    assert sorted(p.name for p in out.iterdir()) == ["summary.json", "trace.csv"]
    assert json.loads((out / "summary.json").read_text())["partial"] is True
    assert len(read_csv(out / "trace.csv")["t"]) == 30
    assert leftovers(tmp_path) == []
