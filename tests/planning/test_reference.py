import numpy as np
import pytest

from llampc.errors import LlampcInputError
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


def test_launch_cap_places_the_reference_at_the_speed_reachable_from_the_car(setup):
    track, rl = setup
    lib = ConstantLibrary(len(rl.s), 3.0)
    free = Planner(rl, lib, track, horizon=20, dt=0.02)
    capped = Planner(rl, lib, track, horizon=20, dt=0.02, settings=PlannerSettings(launch_accel=5.0))
    slow = np.r_[rl.xy[10], 0, 0.5, 0, 0]
    r0, r1 = free.reference(slow, mu=1.0), capped.reference(slow, mu=1.0)
    s0 = r1.s0
    # the capped points follow v(s) = sqrt(0.5^2 + 2 a (s - s0)), reached at t = (v - 0.5) / a: the
    # speeds to the linear interpolation between 4 cm nodes, the times to the planner's trapezoidal
    # quadrature of 1/v on them (steep in the first node interval)
    v = np.sqrt(0.25 + 10.0 * (r1.s - s0))
    np.testing.assert_allclose(r1.v, v, rtol=3e-2)       # up to 3 % below it in the first interval
    np.testing.assert_allclose(r1.v[5:], v[5:], rtol=5e-3)
    np.testing.assert_allclose((v - 0.5) / 5.0, 0.02 * np.arange(1, 21), atol=6e-3)
    assert np.all(r1.s < r0.s) and np.all(np.diff(r1.s, 2) >= -1e-12)  # accelerating, behind the free one
    fast = np.r_[rl.xy[10], 0, 3.0, 0, 0]   # at the profile's speed the cap does not bind: same reference
    a, b = free.reference(fast, mu=1.0), capped.reference(fast, mu=1.0)
    np.testing.assert_array_equal(a.s, b.s)
    np.testing.assert_array_equal(a.v, b.v)


def test_reference_wraps_across_start_line(setup):
    track, rl = setup
    lib = ConstantLibrary(len(rl.s), 2.0)
    pl = Planner(rl, lib, track, horizon=20, dt=0.02)
    x = np.r_[rl.xy[-2], 0, 1, 0, 0]
    ref = pl.reference(x, mu=1.0)
    assert ref.s[-1] > rl.length  # unwrapped arc length continues past the line
    step = np.linalg.norm(np.diff(ref.xy, axis=0), axis=1)
    np.testing.assert_allclose(step, 2.0 * pl.settings.speed_scale * 0.02, rtol=0.05)  # no jump at the start line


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


def test_planner_rejects_bad_horizon_and_dt(setup):
    track, rl = setup
    with pytest.raises(LlampcInputError, match="horizon"):
        Planner(rl, ConstantLibrary(len(rl.s), 1.0), track, horizon=0, dt=0.02)
    with pytest.raises(LlampcInputError, match="dt"):
        Planner(rl, ConstantLibrary(len(rl.s), 1.0), track, horizon=5, dt=0.0)


def _global_reference(pl, s0, mu):
    """The definition, over the whole lap: T(s) = int ds / v from the start line (trapezoidal in 1/v),
    s_k = T^-1(T(s0) + k dt) with whole laps added past the line."""
    v = np.maximum(np.asarray(pl.library.speed(mu), float) * pl.settings.speed_scale, pl.settings.min_speed)
    s_ext, v_ext = np.append(pl.s, pl.length), np.append(v, v[0])
    inv = 1.0 / v_ext
    T = np.concatenate([[0.0], np.cumsum(np.diff(s_ext) * 0.5 * (inv[1:] + inv[:-1]))])
    t = np.interp(s0, s_ext, T) + pl.dt * np.arange(1, pl.H + 1)
    laps = np.floor(t / T[-1])
    sw = np.interp(t - laps * T[-1], T, s_ext)
    return sw + laps * pl.length, np.interp(sw, s_ext, v_ext)


class WavyLibrary:
    def __init__(self, s, length):
        self.s, self.length = s, length

    def speed(self, mu):
        return mu * (2.0 + np.sin(2 * np.pi * 3 * self.s / self.length))


def test_local_lookahead_matches_the_whole_lap_definition(setup):
    """The hot path integrates T(s) only over the segments the horizon reaches; it must give the
    points of the whole-lap definition everywhere on the lap, across the start line, at any mu."""
    track, rl = setup
    rng = np.random.default_rng(3)
    for H, dt in ((20, 0.02), (60, 0.05)):           # the second needs the slice to grow
        pl = Planner(rl, WavyLibrary(rl.s, rl.length), track, horizon=H, dt=dt)
        for k in list(rng.integers(0, len(rl.s), 40)) + [len(rl.s) - 1, len(rl.s) - 2, 0]:
            mu = rng.uniform(0.3, 1.2)
            pl.reset()
            x = np.r_[rl.xy[k] + rng.normal(0, 0.01, 2), 0, 1, 0, 0]
            ref = pl.reference(x, mu)
            s_exp, v_exp = _global_reference(pl, ref.s0, mu)
            np.testing.assert_allclose(ref.s, s_exp, rtol=0, atol=1e-9)
            np.testing.assert_allclose(ref.v, v_exp, rtol=0, atol=1e-9)
            # positions on the race line at those arc lengths
            sw = np.mod(s_exp, rl.length)
            xy = np.column_stack([np.interp(sw, np.append(rl.s, rl.length), np.append(rl.xy[:, c], rl.xy[0, c]))
                                  for c in (0, 1)])
            np.testing.assert_allclose(ref.xy, xy, rtol=0, atol=1e-9)


class SpeedOnly:
    """A library exposing only ``speed(mu)``: the planner then uses whole profiles."""

    def __init__(self, lib):
        self.lib = lib

    def speed(self, mu):
        return self.lib.speed(mu)


def test_library_slice_path_is_bit_identical_to_whole_profiles(setup):
    """With a SpeedProfileLibrary the planner interpolates in mu only the slice the horizon reaches;
    references must equal those from whole profiles bit for bit, mu changing every step (also beyond
    the grid), along a lap that crosses the start line."""
    from llampc.planning import SpeedProfileLibrary

    track, rl = setup
    K = len(rl.s)
    grid = np.array([0.3, 0.6, 0.9, 1.2])
    v = np.stack([2.0 * m + 0.3 * np.sin(2 * np.pi * rl.s / rl.length * (3 + i)) for i, m in enumerate(grid)])
    class CountingLibrary(SpeedProfileLibrary):
        whole = [0]                      # calls of speed(mu): the whole profile at mu

        def speed(self, mu):
            self.whole[0] += 1
            return super().speed(mu)

    lib = CountingLibrary(grid, rl.s, rl.length, v, v)
    settings = PlannerSettings(speed_scale=0.9, min_speed=0.8)
    fast = Planner(rl, lib, track, horizon=20, dt=0.05, settings=settings)
    slow = Planner(rl, SpeedOnly(lib), track, horizon=20, dt=0.05, settings=settings)
    rng = np.random.default_rng(5)
    for k in list(range(K - 60, K, 3)) + list(range(0, 60, 3)) + list(rng.integers(0, K, 20)):
        mu = float(rng.choice([rng.uniform(0.1, 1.5), 0.3, 1.2, 0.2, 2.0]))
        x = np.r_[rl.xy[k] + rng.normal(0, 0.01, 2), 0, 1, 0, 0]
        before = lib.whole[0]
        a = fast.reference(x, mu)
        assert lib.whole[0] == before        # the slice path never asks for a whole profile
        b = slow.reference(x, mu)
        for name in ("xy", "s", "v"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.s0 == b.s0 and a.e0 == b.e0
        assert np.array_equal(a.corridor.lo, b.corridor.lo) and np.array_equal(a.corridor.hi, b.corridor.hi)
    assert lib.whole[0] > 0                  # the other path does
