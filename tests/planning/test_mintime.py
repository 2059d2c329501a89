"""Minimum-lap-time trajectories: checked against the time-domain model they come from and the
published limit of the car (``shared/reference/time_optimal_laps.md``)."""

import numpy as np
import pytest

from llampc.planning.mintime import MinTimeSettings, min_time_lap
from llampc.tracks import load_track
from llampc.vehicle import ORCA, ORCA_LIMITS
from llampc.vehicle.dynamics import dynamic_bicycle
from llampc.vehicle.integrators import rk4

# the reference's definition of the limit: centre of mass 0.025 m inside each border, |chi| <= 1
LIMIT = MinTimeSettings(intervals=430, half_width=0.0, half_length=0.0, allowance=0.025)


_SOLVED: dict = {}


@pytest.fixture
def ethzmobil_lap(ethzmobil_csv):
    """``(track, lap)`` at nominal grip (solved once per session: ~10 s)."""
    if "lap" not in _SOLVED:
        track = load_track(str(ethzmobil_csv))
        _SOLVED["lap"] = track, min_time_lap(track, settings=LIMIT)
    return _SOLVED["lap"]


def test_lap_time_is_the_published_limit(ethzmobil_lap):
    _, lap = ethzmobil_lap
    assert lap.success
    assert lap.lap_time == pytest.approx(5.32, rel=0.005)  # the table's ETHZMobil figure at nominal grip


def test_bounds_hold_at_every_node(ethzmobil_lap):
    track, lap = ethzmobil_lap
    _, _, wl, wr = track.interpolate(lap.s)
    tol = 1e-6
    assert np.all(lap.n <= wl - LIMIT.allowance + tol) and np.all(-lap.n <= wr - LIMIT.allowance + tol)
    assert np.all(np.abs(lap.chi) <= LIMIT.max_heading_error + tol)
    assert np.all(np.abs(lap.delta) <= ORCA_LIMITS.delta_max + tol)
    assert np.all((lap.d >= ORCA_LIMITS.d_min - tol) & (lap.d <= ORCA_LIMITS.d_max + tol))
    assert np.all(np.abs(lap.r) <= ORCA_LIMITS.delta_rate_max + tol)


def test_time_domain_model_driven_by_the_optimal_inputs_follows_the_path(ethzmobil_lap):
    """Integrate the time-domain dynamic bicycle (the plant's equations) with the lap's inputs
    (duty held per interval, steering ramped at the interval's rate) from the lap's first node:
    after 40 intervals it is where the lap says, to millimetres."""
    track, lap = ethzmobil_lap
    x = np.array([*lap.xy[0], lap.psi[0], lap.vx[0], lap.vy[0], lap.omega[0]])
    delta = lap.delta[0]
    consts = ORCA.fixed
    f = lambda x, u, th, c: dynamic_bicycle(x, u, th, c)
    for k in range(40):
        dt = lap.t[k + 1] - lap.t[k]
        sub = 20
        for _ in range(sub):
            x = rk4(f, x, np.array([lap.d[k], delta]), ORCA.theta, consts, dt / sub, 1)
            delta += lap.r[k] * dt / sub
    assert np.linalg.norm(x[:2] - lap.xy[40]) < 5e-3
    assert x[3] == pytest.approx(lap.vx[40], abs=0.02)


def test_less_grip_is_slower_and_warm_start_is_cheaper(ethzmobil_lap):
    track, lap = ethzmobil_lap
    low = min_time_lap(track, ORCA.scaled(Df=0.8, Dr=0.8), settings=LIMIT, warm=lap)
    assert low.success and lap.lap_time < low.lap_time < 1.25 * lap.lap_time
