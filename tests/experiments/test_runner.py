"""Closed-loop races on a built-in track (small banks, short horizons of time: seconds each)."""

import dataclasses
import json

import numpy as np
import pytest

from llampc.errors import ConfigError
from llampc.experiments.runner import RaceSettings, load_config, run_race, write_outputs

FAST = RaceSettings(track="oval", laps=1, bank_size=2000, scenario="constant")


@pytest.fixture(scope="module")
def oracle_lap():
    return run_race(dataclasses.replace(FAST, controller="oracle"))


def test_oracle_completes_a_lap_on_track(oracle_lap):
    s = oracle_lap.summary
    assert s["end_reason"] == "laps_completed" and s["laps_completed"] == 1
    assert s["violation_time_s"] == 0.0
    assert s["mean_deviation_m"] < 0.04  # the paper reports 0.04 m
    assert s["solver_failures"] == 0
    # a lap can not be faster than the planned (feasible, friction-limited) profile allows by much
    lap = s["lap_times_s"][0]
    assert 4.0 < lap < 12.0


def test_lla_selects_models_and_estimates_mu_on_constant_friction():
    res = run_race(dataclasses.replace(FAST, controller="lla", max_time=4.0))
    tr = res.trace
    assert np.all(tr["model_index"][:8] == -1)          # nominal model while k < W
    assert np.all(tr["model_index"][12:] >= 0)          # then a bank model
    late = tr["t"] > 2.0
    assert np.mean(np.abs(tr["mu_est"][late] - tr["mu_true"][late])) < 0.1
    assert res.summary["violation_time_s"] == 0.0


def test_same_seed_same_trace_different_seed_different_bank():
    short = dataclasses.replace(FAST, controller="lla", max_time=1.0)
    a, b = run_race(short), run_race(short)
    for k in ("x", "y", "vx", "d", "delta", "mu_est", "model_index"):
        np.testing.assert_array_equal(a.trace[k], b.trace[k])
    c = run_race(dataclasses.replace(short, seed=1))
    assert not np.array_equal(a.trace["model_index"], c.trace["model_index"])


def test_outputs_written(tmp_path, oracle_lap):
    out = write_outputs(oracle_lap, tmp_path / "run", plots=True)
    summary = json.loads((out / "summary.json").read_text())
    for key in ("track", "controller", "scenario", "seed", "bank_size", "window", "laps_completed",
                "lap_times_s", "violation_time_s", "mean_deviation_m", "step_time_ms", "mpc_cost_mean",
                "mu_abs_error_mean", "solver_failures"):
        assert key in summary
    assert set(summary["step_time_ms"]) >= {"median", "p99", "max"}
    header = (out / "trace.csv").read_text().splitlines()[0].split(",")
    for col in ("t", "x", "y", "psi", "vx", "vy", "omega", "d", "delta", "mu_true", "mu_est",
                "model_index", "on_track", "step_time_ms"):
        assert col in header
    for png in ("trajectory.png", "mu.png", "speed.png"):
        assert (out / png).stat().st_size > 1000


def test_config_file_strict(tmp_path):
    p = tmp_path / "race.toml"
    p.write_text('controller = "oracle"\nlaps = 2\n[mpc]\nq = 100.0\n')
    s, tables = load_config(p)
    assert s.controller == "oracle" and s.laps == 2 and tables["mpc"]["q"] == 100.0
    p.write_text('controler = "oracle"\n')
    with pytest.raises(ConfigError, match="did you mean 'controller'"):
        load_config(p)
    p.write_text('laps = "three"\n')
    with pytest.raises(ConfigError, match="laps"):
        load_config(p)
    p.write_text('[mcp]\nq = 1.0\n')
    with pytest.raises(ConfigError, match="did you mean 'mpc'"):
        load_config(p)
    with pytest.raises(ConfigError, match="horizon"):
        RaceSettings(horizon=0)
