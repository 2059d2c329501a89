"""Closed-loop races on a built-in track (small banks, short horizons of time: seconds each)."""

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from llampc import __version__
from llampc.errors import ConfigError
from llampc.experiments.metrics import summarize
from llampc.experiments.outputs import write_json
from llampc.experiments.runner import (
    TRACE_COLUMNS,
    RaceEnd,
    RaceSettings,
    RaceSummary,
    load_config,
    run_race,
    write_outputs,
)
from llampc.settings import to_dict
from llampc.tracks import DEFAULT_TRACK, load_track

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


# -- the summary -----------------------------------------------------------------------------------
SUMMARY_KEYS = ["track", "controller", "scenario", "seed", "bank_size", "window", "horizon", "laps_target",
                "laps_completed", "lap_times_s", "race_time_s", "violation_time_s", "mean_deviation_m",
                "max_deviation_m", "step_time_ms", "mpc_cost_mean", "mu_abs_error_mean", "solver_failures",
                "rejected_samples", "end_reason", "partial", "fallbacks", "substituted_observations",
                "sim_time_s", "wall_time_s", "controller_info", "settings", "llampc_version",
                "mu_std_mean"]
"""The keys of summary.json, in order, as every earlier version wrote them."""


def _summary_as_built_before(settings, result):
    """summary.json as run_race built it before the typed RaceSummary (commit 905294b), from the
    race's trace; wall time and controller info taken from the race, the track of the settings
    resolved (the one change)."""
    tr, lla = result.trace, settings.controller == "lla"
    fallback = tr["fallback"].astype(str)
    with np.errstate(all="ignore"):
        metrics = summarize(tr, result.track.length, settings.dt, settings.laps)
    return {"track": result.track.name, "controller": settings.controller, "scenario": settings.scenario,
            "seed": settings.seed, "bank_size": settings.bank_size if lla else None,
            "window": settings.window if lla else None, "horizon": settings.horizon, "laps_target": settings.laps,
            **metrics, "end_reason": result.summary["end_reason"], "partial": False,
            "fallbacks": {f: int(np.sum(fallback == f)) for f in ("shifted", "brake")},
            "substituted_observations": int(np.sum(np.asarray(tr["obs_substituted"], bool))),
            "sim_time_s": float(tr["t"][-1]), "wall_time_s": result.summary["wall_time_s"],
            "controller_info": result.summary["controller_info"],
            "settings": dict(to_dict(settings), track=settings.track or DEFAULT_TRACK),
            "llampc_version": __version__, "mu_std_mean": None}


@pytest.fixture(scope="module")
def lla_default_track():
    settings = RaceSettings(controller="lla", bank_size=300, scenario="constant", max_time=0.6)
    return settings, run_race(settings)


@pytest.mark.parametrize("which", ["oracle_lap", "lla_default_track"])
def test_summary_is_typed_and_serialises_to_the_keys_and_values_of_before(which, request, tmp_path):
    if which == "oracle_lap":
        settings, result = dataclasses.replace(FAST, controller="oracle"), request.getfixturevalue(which)
    else:
        settings, result = request.getfixturevalue(which)
    # write_outputs adds the names of the plots it wrote (test_outputs_written): not the race's
    result = dataclasses.replace(result, summary={k: v for k, v in result.summary.items() if k != "plots"})
    typed = result.outcome
    assert isinstance(typed, RaceSummary) and typed.to_dict() == result.summary
    assert list(result.summary) == SUMMARY_KEYS == [f.name for f in dataclasses.fields(RaceSummary)]
    assert isinstance(typed.laps_completed, int) and isinstance(typed.partial, bool)
    assert isinstance(typed.violation_time_s, float) and typed.llampc_version == __version__
    written = json.loads((write_outputs(result, tmp_path / "run", plots=False) / "summary.json").read_text())
    write_json(tmp_path / "before.json", _summary_as_built_before(settings, result))
    assert written == json.loads((tmp_path / "before.json").read_text())
    with pytest.raises(ConfigError, match="missing end_reason"):
        RaceSummary.from_dict({k: v for k, v in result.summary.items() if k != "end_reason"})


def test_the_summary_settings_rerun_the_same_race(lla_default_track, tmp_path):
    settings, result = lla_default_track
    assert settings.track == "" and result.summary["track"] == DEFAULT_TRACK
    assert result.summary["settings"]["track"] == DEFAULT_TRACK            # not '': the track raced
    again = run_race(RaceSettings(**result.summary["settings"]))
    for k in TRACE_COLUMNS:
        if k != "step_time_ms":
            np.testing.assert_array_equal(again.trace[k], result.trace[k])
    assert again.summary["settings"] == result.summary["settings"]


def test_the_trace_has_a_column_per_trace_column(oracle_lap):
    tr = oracle_lap.trace
    assert list(tr) == list(TRACE_COLUMNS) and len({len(v) for v in tr.values()}) == 1
    assert tr["t"][0] == pytest.approx(0.02) and np.all(np.diff(tr["t"]) > 0)


# -- the end of a race -------------------------------------------------------------------------------
class _Driver:
    """Steps of 0.02 s for :class:`RaceEnd`: ``speed`` m/s along the oval, on or off it, facing along
    it or backwards."""

    def __init__(self, settings):
        self.track = load_track("oval")
        self.end = RaceEnd(settings, self.track)
        self.k, self.s = 0, 0.0

    def step(self, speed=2.0, on_track=True, backwards=False):
        self.k += 1
        self.s += speed * 0.02
        heading = float(self.track.interpolate(np.array(self.s))[1]) + (math.pi if backwards else 0.0)
        res = SimpleNamespace(t=self.k * 0.02, s=self.s, lap=int(self.s // self.track.length),
                              on_track=on_track, x=np.array([0.0, 0.0, heading, speed, 0.0, 0.0]))
        return res.t, self.end.check(res)

    def until_end(self, **kw):
        for _ in range(1000):
            t, reason = self.step(**kw)
            if reason is not None:
                return t, reason
        return None, None


def test_race_end_laps_completed_when_the_lap_count_is_reached():
    d = _Driver(RaceSettings(laps=1))
    t, reason = d.until_end(speed=3.0)
    assert reason == "laps_completed" and t == pytest.approx(d.track.length / 3.0, abs=0.021)


def test_race_end_stuck_after_3_s_without_progress():
    d = _Driver(RaceSettings())
    for _ in range(10):                                      # 0.4 m in 0.2 s, then standing still
        assert d.step()[1] is None
    t, reason = d.until_end(speed=0.0)
    assert reason == "stuck" and t == pytest.approx(0.2 + 3.0, abs=0.021)


@pytest.mark.parametrize("limit", [0.5, 0.0])
def test_race_end_off_track_for_longer_than_the_limit(limit):
    d = _Driver(RaceSettings(max_off_track_time=limit))
    for _ in range(50):
        assert d.step()[1] is None
    assert d.step(on_track=False)[1] is None                 # off during the step to t = 1.02
    assert d.step()[1] is None                               # back on: the clock restarts
    if limit:
        t, reason = d.until_end(on_track=False)              # off from t = 1.04
        assert reason == "off_track" and t == pytest.approx(1.04 + 0.5 + 0.02, abs=1e-9)
    else:                                                    # 0 = never
        assert all(d.step(on_track=False)[1] is None for _ in range(200))


def test_race_end_spun_when_facing_backwards_for_longer_than_the_limit():
    d = _Driver(RaceSettings(max_spin_time=0.3))
    for _ in range(10):
        assert d.step()[1] is None
    t, reason = d.until_end(backwards=True)                  # backwards from t = 0.2
    assert reason == "spun" and t == pytest.approx(0.2 + 0.3 + 0.02, abs=1e-9)


# -- progress ------------------------------------------------------------------------------------------
def test_race_progress_reaches_a_log_as_lines(capsys):
    run_race(dataclasses.replace(FAST, controller="nominal", max_time=0.4), progress=True)
    err = capsys.readouterr().err                            # stderr is not a terminal here
    lines = err.splitlines()
    assert "\r" not in err and err.endswith("\n") and len(lines) >= 2
    first = next(i for i, line in enumerate(lines) if line.startswith("race "))
    assert all(line.startswith("planning ") for line in lines[:first])  # a cold plan cache plans first
    assert lines[first].startswith("race oval nominal:   0%") and "ETA" in lines[first]
    assert lines[-1].startswith("race oval nominal: 100%") and "lap 1/1, t 0.40 s" in lines[-1]
    run_race(dataclasses.replace(FAST, controller="nominal", max_time=0.1))
    assert capsys.readouterr().err == ""                     # progress is off by default


def test_default_time_limit_is_20_s_per_lap_or_a_lap_at_1_m_per_s_on_long_tracks():
    s = RaceSettings(laps=3)
    assert s.time_limit_on(17.0) == 60.0 and s.time_limit_on(2300.0) == 3 * 2300.0
    assert s.run_steps_on(2300.0) == 3 * 2300 * 50
    assert RaceSettings(laps=3, max_time=7.0).time_limit_on(2300.0) == 7.0   # an explicit limit is kept
