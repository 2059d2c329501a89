import numpy as np
import pytest
from scipy.optimize import fsolve

from llampc.planning import (
    RaceLine,
    SpeedProfileSettings,
    braking_deceleration,
    build_library,
    cornering_table,
)
from llampc.vehicle import ORCA, ORCA_LIMITS, get_model, rk4

F = get_model("dynamic")


def kappa_line(kappa, length):
    """A RaceLine with a prescribed curvature profile (the speed planner only uses s, kappa)."""
    k = len(kappa)
    s = np.arange(k) * length / k
    return RaceLine(xy=np.c_[s, 0 * s], s=s, psi=0 * s, kappa=np.asarray(kappa, float), length=length,
                    offset=0 * s)


def steady_state_ok(V, kappa, mu, guess):
    """Oracle: solve xdot[3:6] = 0 of the true model on a circle (fsolve), check the input bounds."""
    theta = ORCA.scaled(Df=mu / ORCA.mu, Dr=mu / ORCA.mu).theta

    def res(z):
        vy, delta, d = z
        vx = np.sqrt(max(V ** 2 - vy ** 2, 1e-9))
        return F.numpy([0, 0, 0, vx, vy, V * kappa], [d, delta], theta, ORCA.fixed)[3:6] * [1, 1, 0.01]

    z, info, ier, _ = fsolve(res, guess, full_output=True, xtol=1e-12)
    vy, delta, d = z
    vx = np.sqrt(V ** 2 - vy ** 2)
    alpha_r = np.arctan2(V * kappa * ORCA.lr - vy, vx)
    ok = (ier == 1 and np.max(np.abs(res(z))) < 1e-8 and abs(delta) <= ORCA_LIMITS.delta_max + 1e-9
          and d <= ORCA_LIMITS.d_max + 1e-9 and np.arctan(ORCA.Br * alpha_r) * ORCA.Cr <= np.pi / 2)
    return ok, z


def max_circle_speed(kappa, mu):
    """Largest speed with a feasible steady state on a circle, by continuation in speed + bisection."""
    guess, V, dv = np.zeros(3), 0.3, 0.05
    while True:
        ok, z = steady_state_ok(V + dv, kappa, mu, guess)
        if not ok:
            if dv < 1e-5:
                return V
            dv /= 2
            continue
        V, guess = V + dv, z


@pytest.mark.parametrize("radius", [0.25, 0.6, 1.5])
def test_circle_profile_is_steady_state_cornering_speed(radius):
    mus = np.array([0.5, 0.909])
    lib = build_library(kappa_line(np.full(200, 1 / radius), 2 * np.pi * radius), mus=mus)
    for i, mu in enumerate(mus):
        v = lib.v[i]
        assert np.ptp(v) < 1e-6 * v.mean()                      # constant on a circle
        assert v.mean() == pytest.approx(max_circle_speed(1 / radius, mu), rel=0.01)


def test_acceleration_segment_follows_motor_ode():
    # a slow corner (kappa = 4 over 1 m), then a 25 m straight: right after the corner the planned
    # speed is the true plant's full-throttle run from the corner exit speed
    K, length = 800, 26.0
    s = np.arange(K) * length / K
    kappa = np.where(s < 1.0, 4.0, 0.0)
    lib = build_library(kappa_line(kappa, length), mus=[0.909])
    v = lib.v[0]
    i0 = int(np.searchsorted(s, 1.0))
    x = np.array([0.0, 0, 0, v[i0], 0, 0])
    xs, vs = [0.0], [x[3]]
    while xs[-1] < 8.0:
        x = rk4(F.numpy, x, np.array([ORCA_LIMITS.d_max, 0.0]), ORCA.theta, ORCA.fixed, 0.002, 1)
        xs.append(x[0])
        vs.append(x[3])
    seg = (s >= s[i0]) & (s < s[i0] + 7.0)
    oracle = np.interp(s[seg] - s[i0], xs, vs)
    np.testing.assert_allclose(v[seg], oracle, rtol=1e-3)
    assert oracle[-1] > 1.5 * oracle[0]                         # it really accelerates


@pytest.mark.parametrize("which, limit, upper", [("ethz", 7.34, 8.25), ("ethzmobil", 5.32, 6.0)])
def test_planned_lap_vs_physical_limit(planned, ethz_csv, ethzmobil_csv, which, limit, upper):
    _, rl, lib = planned(ethz_csv if which == "ethz" else ethzmobil_csv)
    assert limit <= lib.lap_time(0.909) <= upper
    # lap time rises with falling grip, but weakly (actuator-limited braking and top speed)
    assert lib.lap_time(0.5) > lib.lap_time(0.7) > lib.lap_time(0.909) > lib.lap_time(1.2)
    assert lib.lap_time(0.5) < 1.4 * lib.lap_time(0.909)
    # speeds increase with mu everywhere
    assert np.all(np.diff(lib.v, axis=0) >= -1e-9)
    # hairpins are steering-limited: the slowest point is a low speed
    assert 0.5 < lib.speed(0.909).min() < 1.6


def test_decelerations_within_actuator_limit(planned, ethz_csv):
    _, rl, lib = planned(ethz_csv)
    ds = rl.ds
    for v in lib.v:
        vn = np.roll(v, -1)
        dec = (v ** 2 - vn ** 2) / (2 * ds)
        vm = 0.5 * (v + vn)
        # oracle: the true model's deceleration at d = d_min going straight
        straight = np.array([-F.numpy([0, 0, 0, u, 0, 0], [ORCA_LIMITS.d_min, 0], ORCA.theta, ORCA.fixed)[3]
                             for u in vm])
        np.testing.assert_allclose(straight, braking_deceleration(vm), rtol=1e-12)
        assert np.all(dec <= straight * 1.01 + 1e-3)
        assert dec.max() > 0.5 * straight.max()                  # it does brake hard somewhere


def test_library_interpolates_and_clamps_in_mu():
    lib = build_library(kappa_line(np.full(100, 2.0), np.pi), mus=[0.5, 0.7])
    np.testing.assert_allclose(lib.speed(0.6), 0.5 * (lib.v[0] + lib.v[1]))
    np.testing.assert_array_equal(lib.speed(0.1), lib.v[0])
    np.testing.assert_array_equal(lib.speed(5.0), lib.v[1])
    assert lib.speed_at(0.5, 0.3 + lib.length) == pytest.approx(lib.speed_at(0.5, 0.3))
    assert lib.lap_time(0.5) == pytest.approx(lib.length / lib.v[0].mean(), rel=1e-9)


def test_settings_grid_and_bad_input():
    from llampc.errors import ConfigError, LlampcInputError

    mus = SpeedProfileSettings().mus
    assert mus[0] == 0.3 and mus[-1] == pytest.approx(1.2) and len(mus) == 19
    with pytest.raises(ConfigError):
        SpeedProfileSettings(safety_factor=0.0)
    with pytest.raises(LlampcInputError):
        build_library(kappa_line(np.full(10, 1.0), 6.0), mus=[-1.0])


def test_safety_factor_scales_speeds():
    line = kappa_line(np.full(100, 1.0), 2 * np.pi)
    tab = cornering_table([0.909])
    a = build_library(line, mus=[0.909], table=tab)
    b = build_library(line, mus=[0.909], table=tab, settings=SpeedProfileSettings(safety_factor=0.8))
    np.testing.assert_allclose(b.v, 0.8 * a.v)
