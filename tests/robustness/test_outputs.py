"""Outputs under interruption: every file complete or absent; a stopped race keeps its partial trace
with ``partial: true`` and ``end_reason`` ``"interrupted"`` / ``"error: ..."`` (Ctrl-C: exit 130)."""

import dataclasses
import json

import numpy as np
import pytest

from llampc.control.controllers import MPCController
from llampc import fileio
from llampc.experiments import outputs
from llampc.experiments.outputs import read_csv, write_json
from llampc.experiments.runner import RaceFailed, RaceInterrupted, RaceSettings, run_race, write_outputs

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


def test_outputs_interrupted_midway_leave_no_stale_summary(tmp_path, monkeypatch):
    r = run_race(RaceSettings(track="oval", controller="nominal", scenario="constant", max_time=0.2))
    out = write_outputs(r, tmp_path / "run", plots=False)
    assert (out / "summary.json").exists()
    r2 = dataclasses.replace(r, summary=dict(r.summary, seed=99))

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("llampc.experiments.runner.write_csv", boom)
    with pytest.raises(KeyboardInterrupt):
        write_outputs(r2, out, plots=False)
    # the old summary would describe a trace that is no longer the one beside it: it is gone
    assert not (out / "summary.json").exists()
    assert leftovers(out) == []
