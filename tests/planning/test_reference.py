import numpy as np
import pytest

from llampc.planning.raceline import centre_line
from llampc.planning.reference import Planner, PlannerSettings
from llampc.tracks import DEFAULT_TRACK, load_track


class ConstantLibrary:
    def __init__(self, K, v):
        self.K, self.v = K, v

    def speed(self, mu):
        return np.full(self.K, self.v * mu)


@pytest.fixture(scope="module")
def setup():
    track = load_track(DEFAULT_TRACK)
    rl = centre_line(track.centre, step=0.04)
    return track, rl


def test_reference_points_spaced_by_speed_times_dt(setup):
    track, rl = setup
    lib = ConstantLibrary(len(rl.s), 2.0)
    pl = Planner(rl, lib, track, horizon=20, dt=0.02, settings=PlannerSettings(speed_scale=0.5))
    x = np.r_[rl.xy[10], 0, 1, 0, 0]
    ref = pl.reference(x, mu=1.0)
    # v = 2.0 * mu * 0.5 = 1 m/s -> 2 cm per step along the line
    np.testing.assert_allclose(np.diff(ref.s), 0.02, atol=1e-12)
    assert ref.s[0] == pytest.approx(rl.s[10] + 0.02, abs=1e-6)
    assert abs(ref.e0) < 1e-9
    # the reference points lie on the race line (chord error of a 4 cm polyline is sub-mm)
    s_trk, n = track.project(ref.xy)
    assert np.all(np.abs(n) < 2e-3)
    # corridor: the centre points and normals match the track at those points
    assert np.all(ref.corridor.lo < 0) and np.all(ref.corridor.hi > 0)
    np.testing.assert_allclose(np.linalg.norm(ref.corridor.n, axis=1), 1.0, atol=1e-9)


def test_reference_wraps_across_start_line(setup):
    track, rl = setup
    lib = ConstantLibrary(len(rl.s), 2.0)
    pl = Planner(rl, lib, track, horizon=20, dt=0.02)
    x = np.r_[rl.xy[-2], 0, 1, 0, 0]
    ref = pl.reference(x, mu=1.0)
    assert ref.s[-1] > rl.length  # unwrapped arc length continues past the line
    step = np.linalg.norm(np.diff(ref.xy, axis=0), axis=1)
    np.testing.assert_allclose(step, 2.0 * 0.9 * 0.02, rtol=0.05)  # no jump at the start line


def test_lateral_error_sign_and_lost_car_recovers(setup):
    track, rl = setup
    lib = ConstantLibrary(len(rl.s), 2.0)
    pl = Planner(rl, lib, track, horizon=5, dt=0.02)
    s0 = rl.s[50]
    nrm = track.normal(s0)
    _, e = pl.project(rl.xy[50] + 0.05 * nrm)
    assert e == pytest.approx(0.05, abs=2e-3)
    _, e = pl.project(rl.xy[len(rl.s) // 2] - 0.03 * track.normal(rl.s[len(rl.s) // 2]))
    assert e == pytest.approx(-0.03, abs=2e-3)  # far jump: global search finds it


def test_planner_rejects_bad_horizon(setup):
    track, rl = setup
    with pytest.raises(ValueError):
        Planner(rl, ConstantLibrary(len(rl.s), 1.0), track, horizon=0, dt=0.02)
