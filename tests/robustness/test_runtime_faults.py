"""Faults during a race: each has a documented safe behaviour and is counted in the summary.

* solver failures (injected through the NMPC's public ``solve``: a problem it cannot solve; the
  solver's own exceptions and failed solves are tested in tests/control/test_mpc.py): shifted previous
  plan, then brake; the race goes on and ``solver_failures`` counts every one;
* NaN/inf in the observed state: the look-back rejects the sample and holds its model
  (``rejected_samples``); the planner and NMPC get the predicted state (``substituted_observations``),
  so the NMPC never fails for it;
* the car leaving the track or spinning: the race ends cleanly with ``off_track`` / ``spun``;
* an unreachable lap count: ``time_limit``.
"""

import dataclasses
import math

import numpy as np
import pytest

from llampc.control.mpc import NMPC
from llampc.experiments.runner import RaceSettings, run_race

FAST = RaceSettings(track="oval", laps=1, bank_size=500, scenario="constant", max_time=2.0)
# LLA-MPC races here use a bank that holds the track at the limit: with 500 models the clean race
# itself touches the oval's border in some versions (0.06 s); in the paper sweep banks of 2516 and more
# never touch, and 2000 models hold this race with either top-K average (measured)
LLA_FAST = dataclasses.replace(FAST, controller="lla", bank_size=2000)


@pytest.fixture(scope="module")
def clean_lla():
    return run_race(LLA_FAST)


def test_injected_solver_failures_fall_back_and_are_counted(monkeypatch):
    original = NMPC.solve
    calls = {"n": 0, "steps": []}
    burst = range(30, 55)         # 25 failures in a row: 19 shifted plans (H = 20), then brake

    def flaky(self, x0, u_prev, ref_xy, boundary=None, p=None):
        k = calls["n"]
        calls["n"] += 1
        if k in burst or (k > 60 and k % 9 == 0):
            calls["steps"].append(k)
            ref_xy = np.full(np.shape(ref_xy), np.nan)    # a problem the solver cannot solve
        return original(self, x0, u_prev, ref_xy, boundary, p)

    monkeypatch.setattr(NMPC, "solve", flaky)
    res = run_race(dataclasses.replace(FAST, controller="oracle", max_time=3.0))
    s, tr = res.summary, res.trace
    assert s["end_reason"] == "time_limit" and not s["partial"]
    assert len(tr["t"]) == 150                               # the race went on to the time limit
    failed = np.flatnonzero(~tr["mpc_success"].astype(bool))
    assert set(calls["steps"]) <= set(failed) and len(calls["steps"]) > 25  # every injected one fails
    assert s["solver_failures"] == failed.size       # and every failure is counted (also a genuine
    assert failed.size <= len(calls["steps"]) + 2    # one, far off the track after 0.5 s open loop)
    fb = tr["fallback"].astype(str)
    assert list(fb[30:49]) == ["shifted"] * 19 and list(fb[49:55]) == ["brake"] * 6
    assert s["fallbacks"] == {"shifted": int(np.sum(fb == "shifted")), "brake": 6}
    assert tr["vx"][54] < tr["vx"][49]                        # braking slows the car down
    assert np.all(tr["mpc_success"][55:60])                   # and the NMPC recovers afterwards
    assert tr["s"][-1] > tr["s"][55] + 1.0                    # and drives on
    # open loop for 0.5 s may take the car off the track, but it comes back and stays on it
    off = np.flatnonzero(~tr["on_track"].astype(bool))
    assert off.size == 0 or (off.min() >= 30 and off.max() < 110), off
    assert np.all(tr["on_track"][110:])


def test_nan_observations_are_rejected_held_and_never_reach_the_nmpc(clean_lla):
    bad = set(range(40, 46)) | set(range(60, 100, 7)) | {20, 21}
    seen = []

    def corrupt(k, x):
        if k in bad:
            x[k % 6] = np.nan if k % 2 else np.inf
        seen.append(x.copy())
        return x

    res = run_race(LLA_FAST, observe=corrupt)
    s, tr = res.summary, res.trace
    assert s["rejected_samples"] == len(bad) and s["substituted_observations"] == len(bad)
    assert s["solver_failures"] == 0                          # the NMPC was never fed NaN
    idx = np.array(sorted(bad))
    assert np.all(tr["sample_rejected"][idx]) and np.all(tr["obs_substituted"][idx])
    # the model is held on a rejected sample (index of the step before)
    held = [k for k in idx if k >= 12]
    assert np.all(tr["model_index"][held] == tr["model_index"][np.array(held) - 1])
    assert np.all(tr["model_index"][15:] >= 0)                # never back to the nominal model
    assert np.all(np.isfinite(tr["mu_est"]))
    # the race is as good as the clean one
    c = clean_lla.summary
    assert s["violation_time_s"] == 0.0
    assert tr["s"][-1] == pytest.approx(clean_lla.trace["s"][-1], rel=0.05)
    assert s["mu_abs_error_mean"] < c["mu_abs_error_mean"] + 0.05


def test_observation_entirely_nan_for_every_controller():
    for controller in ("nominal", "apacrace"):
        res = run_race(dataclasses.replace(FAST, controller=controller, max_time=1.5),
                       observe=lambda k, x: np.full(6, np.nan) if 30 <= k < 35 else x)
        s = res.summary
        assert s["end_reason"] == "time_limit", controller
        assert s["substituted_observations"] == 5 and s["solver_failures"] == 0, controller
        # apacrace: the outage shifts its switch from the kinematic to the ELM model by 5 steps,
        # which can cost a step or two at a border later (0.02 s seen)
        assert s["violation_time_s"] <= (0.0 if controller == "nominal" else 0.1), controller


def test_off_track_ends_the_race_cleanly():
    def lie_y(k, x):   # a position sensor 0.5 m off: the controller drives the car off the track
        if k >= 50:
            x[1] += 0.5
        return x

    res = run_race(dataclasses.replace(FAST, controller="oracle", max_time=6.0, max_off_track_time=0.5),
                   observe=lie_y)
    s, tr = res.summary, res.trace
    assert s["end_reason"] == "off_track" and not s["partial"]
    assert np.all(~tr["on_track"][-25:])                      # the last 0.5 s + 1 step off track
    assert s["sim_time_s"] < 6.0


def test_spin_ends_the_race_cleanly():
    def lie_psi(k, x):  # a heading sensor 180 deg off: the controller turns the car around
        if k >= 50:
            x[2] += math.pi
        return x

    res = run_race(dataclasses.replace(FAST, controller="oracle", max_time=6.0, max_off_track_time=0.0,
                                       max_spin_time=0.5), observe=lie_psi)
    s, tr = res.summary, res.trace
    assert s["end_reason"] == "spun"
    track = res.track
    heading = track.interpolate(tr["s"][-1])[1]
    assert abs(math.remainder(tr["psi"][-1] - heading, 2 * math.pi)) > math.pi / 2   # facing backwards


def test_unreachable_lap_count_stops_at_the_time_limit():
    res = run_race(dataclasses.replace(FAST, controller="nominal", laps=100, max_time=1.0))
    s = res.summary
    assert s["end_reason"] == "time_limit" and s["laps_completed"] == 0
    assert s["sim_time_s"] == pytest.approx(1.0) and len(res.trace["t"]) == 50
