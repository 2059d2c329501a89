"""Minimum-lap-time trajectories: checked against the time-domain model they come from and the
published limit of the car (``shared/reference/time_optimal_laps.md``)."""

import numpy as np
import pytest

from llampc.planning.mintime import MinTimeSettings, min_time_lap
from llampc.planning.reference import PlannerSettings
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


def _drive(lap, k, x, delta, intervals, sub=20):
    """The time-domain dynamic bicycle (the plant's equations) driven from node ``k`` for
    ``intervals`` intervals by the lap's inputs: duty held, steering ramped at the interval's rate."""
    K = lap.s.size
    for j in range(k, k + intervals):
        t_next = lap.t[(j + 1) % K] if (j + 1) % K else lap.lap_time
        dt = (t_next - lap.t[j % K]) / sub
        for _ in range(sub):
            x = rk4(dynamic_bicycle, x, np.array([lap.d[j % K], delta]), ORCA.theta, ORCA.fixed, dt, 1)
            delta += lap.r[j % K] * dt
    return x


def test_time_domain_model_driven_by_the_optimal_inputs_follows_the_path(ethzmobil_lap):
    """The spatial problem is the plant's model: from every node, one interval of the time-domain
    model lands on the next node (< 1 mm; the optimiser would exploit a coarse integration of the
    stiff tyre dynamics), and 40 intervals in a row stay within millimetres."""
    _, lap = ethzmobil_lap
    K = lap.s.size

    def state(k):
        return np.array([*lap.xy[k % K], lap.psi[k % K], lap.vx[k % K], lap.vy[k % K], lap.omega[k % K]])

    err = [np.linalg.norm(_drive(lap, k, state(k), lap.delta[k], 1)[:2] - lap.xy[(k + 1) % K]) for k in range(K)]
    assert max(err) < 1e-3
    x = _drive(lap, 0, state(0), lap.delta[0], 40)
    assert np.linalg.norm(x[:2] - lap.xy[40]) < 5e-3
    assert x[3] == pytest.approx(lap.vx[40], abs=0.02)


def test_slip_and_lateral_speed_bounds_stop_the_low_grip_drift_at_a_small_cost():
    """At Df, Dr x 0.6 the switchback's lap drifts through its corners (body side-slip far above
    0.6 rad, sliding at well over 1.1 m/s); with ``max_slip = 0.6`` every node keeps
    |atan(vy / vx)| <= 0.6, with ``max_lateral_speed = 1.1`` |vy| <= 1.1 m/s, and each lap is at
    most a few per cent slower."""
    track = load_track("switchback")
    low = ORCA.scaled(Df=0.6, Dr=0.6)
    free = min_time_lap(track, low, settings=MinTimeSettings(intervals=200))
    slip = min_time_lap(track, low, settings=MinTimeSettings(intervals=200, max_slip=0.6), warm=free)
    slide = min_time_lap(track, low, settings=MinTimeSettings(intervals=200, max_lateral_speed=1.1), warm=free)
    assert free.success and slip.success and slide.success
    assert np.max(np.abs(np.arctan2(free.vy, free.vx))) > 0.8 and np.max(np.abs(free.vy)) > 1.5
    assert np.max(np.abs(np.arctan2(slip.vy, slip.vx))) <= 0.6 + 1e-6
    assert np.max(np.abs(slide.vy)) <= 1.1 + 1e-6
    for lap in (slip, slide):
        assert free.lap_time < lap.lap_time < 1.04 * free.lap_time


def test_scale_free_lateral_speed_bound_follows_friction_width_and_scale():
    """``lateral_speed_ratio x sqrt(mu g w)``: the same ratio gives a car and track k times larger
    sqrt(k) times the bound (the Froude scaling of speeds), a lap at 0.6 of the friction sqrt(0.6)
    times it (the time scaling of a lap); with ``max_lateral_speed`` too, the smaller one binds."""
    from llampc.planning.mintime import lateral_speed_bound

    wl, wr = np.array([0.2, 0.3]), np.array([0.2, 0.1])
    st = MinTimeSettings(lateral_speed_ratio=1.1)
    b = lateral_speed_bound(st, 0.9, wl, wr)
    np.testing.assert_allclose(b, 1.1 * np.sqrt(0.9 * 9.81 * 0.2))
    np.testing.assert_allclose(lateral_speed_bound(st, 0.9, 100 * wl, 100 * wr), 10 * b)
    np.testing.assert_allclose(lateral_speed_bound(st, 0.54, wl, wr), np.sqrt(0.6) * b)
    both = MinTimeSettings(lateral_speed_ratio=1.1, max_lateral_speed=1.0)
    np.testing.assert_allclose(lateral_speed_bound(both, 0.9, wl, wr), np.minimum(b, 1.0))
    assert lateral_speed_bound(MinTimeSettings(), 0.9, wl, wr) is None


def test_scale_free_lateral_speed_bound_holds_in_the_low_grip_lap():
    track = load_track("switchback")
    low = ORCA.scaled(Df=0.6, Dr=0.6)
    lap = min_time_lap(track, low, settings=MinTimeSettings(intervals=200, lateral_speed_ratio=1.0))
    _, _, wl, wr = track.interpolate(lap.s)
    bound = np.sqrt(low.mu * 9.81 * 0.5 * (wl + wr))
    assert lap.success and np.max(np.abs(lap.vy) - bound) <= 1e-6
    assert np.max(np.abs(lap.vy) / bound) > 0.99  # it binds (the free lap slides at well over 1.5 m/s)


def test_default_drift_bound_holds_the_laps_of_the_default_reference():
    """The default reference bounds every lap's lateral speed by ``lateral_speed_ratio x sqrt(mu g w)``:
    without it the oval's nominal lap (whose path every lap of the default library follows) drifts
    well above the bound, and after a drop the car's body then left the oval (benchmarks/README.md);
    the bound costs the nominal lap little, and the low-grip lap along its path keeps its own bound."""
    from llampc.planning.mintime import lateral_speed_bound

    ps = PlannerSettings()
    assert ps.lateral_speed_ratio > 0
    track = load_track("oval")
    body = dict(intervals=200, half_width=ps.half_width, allowance=ps.allowance)
    st = MinTimeSettings(**body, lateral_speed_ratio=ps.lateral_speed_ratio)
    free = min_time_lap(track, settings=MinTimeSettings(**body))
    nominal = min_time_lap(track, settings=st, warm=free)
    low_params = ORCA.scaled(Df=0.6, Dr=0.6)
    low = min_time_lap(track, low_params, settings=st, warm=nominal, path_n=nominal.n)
    assert free.success and nominal.success and low.success
    _, _, wl, wr = track.interpolate(nominal.s)
    bound = lateral_speed_bound(st, ORCA.mu, wl, wr)
    assert np.max(np.abs(free.vy) - bound) > 0.3  # [m/s]: the free lap drifts
    assert np.max(np.abs(nominal.vy) - bound) <= 1e-6
    assert np.max(np.abs(low.vy) - lateral_speed_bound(st, low_params.mu, wl, wr)) <= 1e-6
    assert free.lap_time < nominal.lap_time < 1.02 * free.lap_time


def test_low_grip_laps_of_a_library_take_their_own_allowance(tmp_path, monkeypatch):
    """``allowance_low``: the top friction's lap keeps ``allowance`` to the borders, the others
    come closer (down to ``allowance_low``); off (-1), every lap keeps ``allowance``."""
    from llampc.planning import mintime

    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(tmp_path))
    track = load_track("oval")

    def clearance(lib, st):
        _, _, wl, wr = track.interpolate(lib.s)
        return np.min(np.minimum(wl[None] - lib.n, wr[None] + lib.n), axis=1) - st.half_width

    both = MinTimeSettings(intervals=120, path="per-mu", allowance=0.03)
    low = MinTimeSettings(intervals=120, path="per-mu", allowance=0.03, allowance_low=0.01)
    c_both = clearance(mintime.plan_min_time(track, settings=both, factors=(1.0, 0.6)), both)
    c_low = clearance(mintime.plan_min_time(track, settings=low, factors=(1.0, 0.6)), low)
    assert np.all(c_both >= 0.03 - 1e-6) and c_low[1] >= 0.03 - 1e-6  # index 1: the top friction
    assert 0.01 - 1e-6 <= c_low[0] < 0.02
    assert mintime.min_time_cache_key(track, ORCA, ORCA_LIMITS, both, (1.0,)) != \
        mintime.min_time_cache_key(track, ORCA, ORCA_LIMITS, low, (1.0,))


def test_steer_margin_keeps_the_laps_steering_inside_the_reserve():
    """``steer_margin``: the lap steers at most ``(1 - margin) delta_max`` and is no faster than the
    free lap (which steers beyond the reserve on the oval); its cache entry is another one."""
    from llampc.planning import mintime

    track = load_track("oval")
    free = MinTimeSettings(intervals=120)
    kept = MinTimeSettings(intervals=120, steer_margin=0.2)
    lap_free = min_time_lap(track, settings=free)
    lap_kept = min_time_lap(track, settings=kept, warm=lap_free)
    assert lap_free.success and lap_kept.success
    assert np.max(np.abs(lap_free.delta)) > 0.8 * ORCA_LIMITS.delta_max + 1e-6
    assert np.max(np.abs(lap_kept.delta)) <= 0.8 * ORCA_LIMITS.delta_max + 1e-6
    assert lap_kept.lap_time >= lap_free.lap_time - 1e-6
    assert mintime.min_time_cache_key(track, ORCA, ORCA_LIMITS, free, (1.0,)) != \
        mintime.min_time_cache_key(track, ORCA, ORCA_LIMITS, kept, (1.0,))


def test_less_grip_is_slower_and_warm_start_is_cheaper(ethzmobil_lap):
    track, lap = ethzmobil_lap
    low = min_time_lap(track, ORCA.scaled(Df=0.8, Dr=0.8), settings=LIMIT, warm=lap)
    assert low.success and lap.lap_time < low.lap_time < 1.25 * lap.lap_time


# -- the library over a friction grid, and the planner following it -----------------------------
def synthetic_library(track, K=200):
    """Two laps on the centre-line grid: at mu 0.5 on the centre, at mu 1.0 10 mm to the left and faster."""
    from llampc.planning.mintime import MinTimeLibrary

    s = np.arange(K) * track.length / K
    centre, _, _, _ = track.interpolate(s)
    return MinTimeLibrary(s=s, centre=centre, normal=track.normal(s), length=track.length,
                          mus=[0.5, 1.0], n=np.stack([np.zeros(K), np.full(K, 0.01)]),
                          v=np.stack([np.full(K, 1.0), np.full(K, 2.0)]), lap_times=[10.0, 5.0])


def test_library_interpolates_node_by_node_and_clamps():
    track = load_track("oval")
    lib = synthetic_library(track)
    xy_lo, v_lo = lib.trajectory(0.5)
    xy_hi, v_hi = lib.trajectory(1.0)
    xy_mid, v_mid = lib.trajectory(0.75)
    np.testing.assert_allclose(xy_mid, 0.5 * (xy_lo + xy_hi), atol=1e-12)
    np.testing.assert_allclose(v_mid, 1.5)
    np.testing.assert_array_equal(lib.trajectory(0.1)[1], v_lo)   # clamped below
    np.testing.assert_array_equal(lib.trajectory(3.0)[1], v_hi)   # and above
    np.testing.assert_allclose(np.linalg.norm(xy_hi - xy_lo, axis=1), 0.01, atol=1e-12)
    with pytest.raises(Exception, match="finite"):
        lib.trajectory(float("nan"))


def test_planner_follows_a_library_whose_path_moves_with_mu():
    from llampc.planning.mintime import raceline_of
    from llampc.planning.reference import Planner

    track = load_track("oval")
    lib = synthetic_library(track)
    pl = Planner(raceline_of(lib, 1.0), lib, track, horizon=10, dt=0.02, settings=PlannerSettings(path_lock=0.0))
    x = np.array([*lib.centre[0], 0.0, 1.0, 0.0, 0.0])
    for mu, offset, v in ((1.0, 0.01, 2.0), (0.5, 0.0, 1.0), (0.75, 0.005, 1.5)):
        ref = pl.reference(x, mu)
        s_trk, n = track.project(ref.xy)
        np.testing.assert_allclose(n, offset, atol=2e-4)  # on the lap of that mu (chords of the oval)
        np.testing.assert_allclose(ref.v, v, rtol=1e-9)
        assert ref.e0 == pytest.approx(-offset, abs=2e-4)  # the car sits on the centre line


def test_held_path_never_moves_under_the_car_and_reaches_the_new_lap_ahead():
    from llampc.planning.mintime import raceline_of
    from llampc.planning.reference import Planner

    track = load_track("oval")
    lib = synthetic_library(track)
    pl = Planner(raceline_of(lib, 1.0), lib, track, horizon=10, dt=0.02, settings=PlannerSettings(path_lock=0.4, path_start_hold=0.0))
    node = 20
    x = np.array([*(lib.centre[node] + 0.01 * lib.normal[node]), 0.0, 1.0, 0.0, 0.0])  # on the mu = 1 lap
    before = pl.reference(x, 1.0)
    after = pl.reference(x, 0.5)                 # the estimate drops: 0.4 s x 1 m/s held, ramp to 0.8 m
    ahead = (lib.s - lib.s[node]) % lib.length
    n = track.project(pl.xy)[1]
    near = np.minimum(ahead, lib.length - ahead)  # either side; +- one node (the car's segment's start)
    held, new = near < 0.4 - 0.07, near > 0.8 + 0.07
    np.testing.assert_allclose(n[held], 0.01, atol=2e-4)    # under and just ahead of the car: held
    np.testing.assert_allclose(n[new], 0.0, atol=2e-4)      # further on: the new lap's path
    assert after.e0 == pytest.approx(before.e0, abs=1e-12) and after.s0 == pytest.approx(before.s0, abs=1e-12)
    np.testing.assert_allclose(after.v, 1.0)                 # the lower speeds at once, everywhere
    step = np.linalg.norm(np.diff(np.vstack([pl.xy, pl.xy[:1]]), axis=0), axis=1)
    assert step.max() < 1.1 * step.min() + 1e-3             # no jump in the path
    # driving on at the new estimate, the held part is handed over: after a lap, all of it is the new lap's
    for k in range(0, len(lib.s), 5):
        pl.reference(np.array([*lib.centre[(node + k) % len(lib.s)], 0.0, 1.0, 0.0, 0.0]), 0.5)
    np.testing.assert_allclose(track.project(pl.xy)[1], 0.0, atol=2e-4)


def test_fixed_path_library_is_one_path_and_slower_with_less_grip(ethzmobil_csv, tmp_path, monkeypatch):
    from llampc.planning import mintime

    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(tmp_path))
    track = load_track(str(ethzmobil_csv))
    st = MinTimeSettings(intervals=200)
    lib = mintime.plan_min_time(track, settings=st, factors=(1.0, 0.8))
    assert list(lib.mus) == pytest.approx([0.8 * ORCA.mu, ORCA.mu])
    np.testing.assert_array_equal(lib.n[0], lib.n[1])  # one path
    assert lib.lap_times[0] > lib.lap_times[1]
    # cached: a second call solves nothing
    monkeypatch.setattr(mintime, "build_min_time_library", lambda *a, **k: pytest.fail("not cached"))
    again = mintime.plan_min_time(track, settings=st, factors=(1.0, 0.8))
    np.testing.assert_array_equal(again.v, lib.v)


def test_min_curvature_reference_is_the_paper_plan():
    from llampc.planning import plan_track
    from llampc.planning.mintime import plan_reference
    from llampc.planning.reference import PlannerSettings

    track = load_track("oval")
    rl, lib = plan_reference(track, PlannerSettings(reference="min-curvature"))
    rl2, lib2 = plan_track(track)
    np.testing.assert_array_equal(rl.xy, rl2.xy)
    np.testing.assert_array_equal(lib.v, lib2.v)


def test_one_path_library_keeps_the_planner_path_and_moves_only_the_speed():
    from llampc.planning.mintime import MinTimeLibrary, raceline_of
    from llampc.planning.reference import Planner

    track = load_track("oval")
    moving = synthetic_library(track)
    one = MinTimeLibrary(s=moving.s, centre=moving.centre, normal=moving.normal, length=moving.length,
                         mus=moving.mus, n=np.stack([moving.n[1], moving.n[1]]), v=moving.v,
                         lap_times=moving.lap_times)
    assert moving.path_moves and not one.path_moves
    pl = Planner(raceline_of(one, 1.0), one, track, horizon=10, dt=0.02)
    x = np.array([*one.centre[0], 0.0, 1.0, 0.0, 0.0])
    path = pl.xy
    ref_hi, ref_lo = pl.reference(x, 1.0), pl.reference(x, 0.5)
    assert pl.xy is path  # never rebuilt
    np.testing.assert_allclose(track.project(ref_lo.xy)[1], 0.01, atol=2e-4)
    np.testing.assert_allclose(ref_hi.v, 2.0) and np.testing.assert_allclose(ref_lo.v, 1.0)


def test_planner_settings_choose_the_grid_and_the_path_of_the_min_time_library(monkeypatch):
    from llampc.planning import mintime
    from llampc.planning.reference import PlannerSettings

    track = load_track("oval")
    seen = {}

    def fake(track, params, limits, settings, factors, progress=None):
        seen.update(settings=settings, factors=factors)
        return synthetic_library(track)

    monkeypatch.setattr(mintime, "plan_min_time", fake)
    mintime.plan_reference(track, PlannerSettings(path="per-mu", mu_factors=[1.0, 0.6], allowance=0.03,
                                                  max_slip=0.6, max_lateral_speed=1.1, lateral_speed_ratio=0.9,
                                                  allowance_low=0.01, steer_margin=0.05))
    assert seen["factors"] == (1.0, 0.6) and seen["settings"].path == "per-mu"
    assert seen["settings"].allowance == 0.03 and seen["settings"].max_slip == 0.6
    assert seen["settings"].max_lateral_speed == 1.1 and seen["settings"].lateral_speed_ratio == 0.9
    assert seen["settings"].allowance_low == 0.01 and seen["settings"].steer_margin == 0.05
    with pytest.raises(Exception, match="steer_margin"):
        PlannerSettings(steer_margin=0.6)
    with pytest.raises(Exception, match="lateral_speed_ratio"):
        PlannerSettings(lateral_speed_ratio=-0.1)
    with pytest.raises(Exception, match="allowance_low"):
        PlannerSettings(allowance_low=-2.0)
    with pytest.raises(Exception, match="max_slip"):
        PlannerSettings(max_slip=2.0)
    with pytest.raises(Exception, match="max_lateral_speed"):
        PlannerSettings(max_lateral_speed=-1.0)
    with pytest.raises(Exception, match="mu_factors"):
        PlannerSettings(mu_factors=[1.0, -0.5])


def test_held_line_is_driven_at_most_at_its_speeds_time_scaled_to_the_new_friction():
    """After a drop, the part of the old lap kept under the car is driven at most sqrt(mu_new / mu_old)
    times its old speeds (the same trajectory slowed in time is feasible at the lower friction), even
    where the new lap (on another line) is faster; further on, the new lap's path and speeds."""
    from llampc.planning.mintime import MinTimeLibrary, raceline_of
    from llampc.planning.reference import Planner

    track = load_track("oval")
    base = synthetic_library(track)
    K = len(base.s)
    lib = MinTimeLibrary(s=base.s, centre=base.centre, normal=base.normal, length=base.length, mus=[0.5, 1.0],
                         n=base.n, v=np.stack([np.full(K, 1.6), np.full(K, 2.0)]), lap_times=[6.0, 5.0])
    pl = Planner(raceline_of(lib, 1.0), lib, track, horizon=10, dt=0.02, settings=PlannerSettings(path_lock=0.4, path_start_hold=0.0))
    node = 20
    x = np.array([*(lib.centre[node] + 0.01 * lib.normal[node]), 0.0, 1.0, 0.0, 0.0])
    pl.reference(x, 1.0)
    ref = pl.reference(x, 0.5)
    np.testing.assert_allclose(ref.v, 2.0 * np.sqrt(0.5), rtol=1e-12)   # the horizon lies on the held line
    n_ref = track.project(ref.xy)[1]
    np.testing.assert_allclose(n_ref, 0.01, atol=2e-4)
    for k in range(0, K, 5):  # drive on: the held part is handed over to the new lap, path and speeds
        ref = pl.reference(np.array([*lib.centre[(node + k) % K], 0.0, 1.0, 0.0, 0.0]), 0.5)
    np.testing.assert_allclose(track.project(pl.xy)[1], 0.0, atol=2e-4)
    np.testing.assert_allclose(ref.v, 1.6, rtol=1e-12)


def test_estimate_jitter_below_the_hysteresis_moves_the_speeds_not_the_path():
    from llampc.planning.mintime import raceline_of
    from llampc.planning.reference import Planner

    track = load_track("oval")
    lib = synthetic_library(track)
    pl = Planner(raceline_of(lib, 1.0), lib, track, horizon=10, dt=0.02,
                 settings=PlannerSettings(path_lock=0.4, path_hysteresis=0.05, path_start_hold=0.0))
    x = np.array([*lib.centre[20], 0.0, 1.0, 0.0, 0.0])
    pl.reference(x, 1.0)
    xy = pl.xy.copy()
    pl.reference(x, 1.06)                              # above the grid: the top lap, clamped
    ref = pl.reference(x, 0.97)                       # 3 % below the top friction: within the hysteresis
    np.testing.assert_array_equal(pl.xy, xy)
    np.testing.assert_allclose(ref.v, 2.0 - 0.03 / 0.5, rtol=1e-12)  # the speeds of the lap at 0.97
    pl.reference(x, 0.9)                               # 10 %: the path moves (away from the car)
    assert not np.array_equal(pl.xy, xy)
    with pytest.raises(Exception, match="path_hysteresis"):
        PlannerSettings(path_hysteresis=-0.1)


def test_held_line_meets_the_new_one_where_they_cross():
    """The old line is held from the car to the first crossing of the two lines beyond the lock
    distance, the new lap's line from there on (no sideways jump, wherever the car is)."""
    from llampc.planning.mintime import MinTimeLibrary, raceline_of
    from llampc.planning.reference import Planner

    track = load_track("oval")
    base = synthetic_library(track)
    K = len(base.s)
    wave = 0.01 * np.sin(2 * np.pi * base.s / base.length)   # crosses the centre at nodes 0 and K / 2
    lib = MinTimeLibrary(s=base.s, centre=base.centre, normal=base.normal, length=base.length, mus=[0.5, 1.0],
                         n=np.stack([np.zeros(K), wave]), v=base.v, lap_times=base.lap_times)
    pl = Planner(raceline_of(lib, 1.0), lib, track, horizon=10, dt=0.02, settings=PlannerSettings(path_lock=0.4, path_start_hold=0.0))
    node = 20
    x = np.array([*(lib.centre[node] + wave[node] * lib.normal[node]), 0.0, 1.0, 0.0, 0.0])
    pl.reference(x, 1.0)
    pl.reference(x, 0.5)
    n = track.project(pl.xy)[1]
    np.testing.assert_allclose(n[node:K // 2 - 3], wave[node:K // 2 - 3], atol=2e-4)   # held to the crossing
    np.testing.assert_allclose(n[K // 2 + 1:K - 20], 0.0, atol=2e-4)                   # the new line after it
    step = np.linalg.norm(np.diff(np.vstack([pl.xy, pl.xy[:1]]), axis=0), axis=1)
    assert step.max() < 1.1 * step.min() + 1e-3


def test_start_hold_keeps_the_first_path_at_its_own_time_scaled_speeds():
    """``path_start_hold``: in the first ``hold`` seconds an estimate far below the start's friction
    does not move the path; the speeds are capped by the start lap's, time-scaled by
    sqrt(mu / mu_start), even where the lower friction's own lap is faster at a node. After the hold,
    the same estimate moves the path."""
    from llampc.planning.mintime import MinTimeLibrary, raceline_of
    from llampc.planning.reference import Planner

    track = load_track("oval")
    K = 200
    s = np.arange(K) * track.length / K
    centre, _, _, _ = track.interpolate(s)
    lib = MinTimeLibrary(s=s, centre=centre, normal=track.normal(s), length=track.length, mus=[0.5, 1.0],
                         n=np.stack([np.zeros(K), np.full(K, 0.01)]),
                         v=np.stack([np.full(K, 1.8), np.full(K, 2.0)]), lap_times=[6.0, 5.0])
    st = PlannerSettings(path_lock=0.4, path_start_hold=0.5)
    pl = Planner(raceline_of(lib, 1.0), lib, track, horizon=10, dt=0.02, settings=st)
    x = np.array([*(lib.centre[20] + 0.01 * lib.normal[20]), 0.0, 1.0, 0.0, 0.0])
    pl.reference(x, 1.0)
    for _ in range(20):  # 0.4 s < hold
        ref = pl.reference(x, 0.5)
        np.testing.assert_allclose(track.project(pl.xy)[1], 0.01, atol=2e-4)
        np.testing.assert_allclose(ref.v, 2.0 * np.sqrt(0.5), rtol=1e-9)
    for _ in range(10):  # past the hold
        ref = pl.reference(x, 0.5)
    assert np.min(track.project(pl.xy)[1]) < 2e-4  # moved (held near the car, the new lap further on)
    np.testing.assert_allclose(ref.v, np.minimum(1.8, 2.0 * np.sqrt(0.5)), rtol=1e-9)  # the held part
    free = Planner(raceline_of(lib, 1.0), lib, track, horizon=10, dt=0.02, settings=PlannerSettings(path_lock=0.4, path_start_hold=0.0))
    free.reference(x, 1.0)
    free.reference(x, 0.5)
    assert np.min(track.project(free.xy)[1]) < 2e-4  # without the hold it moves at once
