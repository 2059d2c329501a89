"""LLAController with the look-back preparation phase: the same closed loop bit for bit."""

import dataclasses

import numpy as np
import pytest

from llampc.adaptation import c_available
from llampc.adaptation.lookback import PLAIN_ESTIMATE
from llampc.control.controllers import Observation
from llampc.control.factory import build_controller
from llampc.experiments.runner import RaceSettings
from llampc.planning import plan_track
from llampc.simulation import Simulator, scenario_from_name, start_state
from llampc.tracks import load_track
from llampc.vehicle import ORCA, ORCA_LIMITS

needs_c = pytest.mark.skipif(not c_available(), reason="compiled bank kernel not built")


@pytest.fixture(scope="module")
def planned():
    track = load_track("oval")
    return (track,) + tuple(plan_track(track))


def count_prepares(lookback) -> list:
    """Wrap ``lookback.prepare`` (public) to record what each call returned."""
    made, prepare = [], lookback.prepare

    def counted(x_prev, u_prev):
        made.append(prepare(x_prev, u_prev))
        return made[-1]

    lookback.prepare = counted
    return made


def push_out_of_box(nmpc, steps):
    """Wrap ``nmpc.solve`` (public) so that on its calls number ``steps`` (0-based: one call a step) the first input's
    throttle is 0.05 above the box: the plant clips it, as it clips an input the QP's tolerance left
    just outside. Whether the closed loop's own inputs ever leave the box depends on the CPU and the
    libraries' rounding, so the clipped-input path of the preparation is exercised this way."""
    solve, calls = nmpc.solve, [0]

    def pushed(*args, **kwargs):
        res = solve(*args, **kwargs)
        calls[0] += 1
        if calls[0] - 1 in steps:
            u = np.array(res.u, float)
            u[0, 0] = nmpc.limits.upper[0] + 0.05
            res = dataclasses.replace(res, u=u)
        return res

    nmpc.solve = pushed


def drive(planned, prepare_ahead, steps=45, nan_at=(20,), pushed_at=(8, 30)):
    """Controller + plant closed loop (as the race runner and the benchmark step it), friction drop
    included; the observation at the steps ``nan_at`` has a NaN (a rejected sample), and the
    controller's input at the steps ``pushed_at`` (0-based) leaves the box (:func:`push_out_of_box`)."""
    track, rl, lib = planned
    settings = RaceSettings(controller="lla", bank_size=3000, scenario="sudden", window=5)
    tables = {"lookback": {"prepare_ahead": prepare_ahead, **PLAIN_ESTIMATE}, "mpc": {"rti_max_iter": 1}}
    ctrl = build_controller(settings, tables, track, rl, lib)
    push_out_of_box(ctrl.nmpc, pushed_at)
    sim = Simulator(ORCA, ORCA_LIMITS, schedule=scenario_from_name("sudden", track.name), track=track,
                    dt=settings.dt, substeps=settings.plant_substeps)
    x0 = start_state(track)
    x, u_prev = sim.reset(x0), np.zeros(2)
    ctrl.reset(x0)
    made = count_prepares(ctrl.lookback)
    trace, expect_prepared, prepared_with, clipped = [], 0, None, 0
    for k in range(steps):
        xo = x.copy()
        if k in nan_at:
            xo[4] = np.nan
        u = ctrl.step(Observation(t=sim.t, x=xo, u_prev=u_prev))
        ctrl.prepare_next()  # the preparation phase, as the race runner and the benchmark call it
        d = ctrl.diagnostics
        trace.append((u.tobytes(), d.model_index, d.mu_est, d.sample_rejected))
        # the prediction prepared at step k - 1 is usable when that observation was accepted and this
        # one is too; the controller prepares with the input clipped as the plant clips it
        expect_prepared += prepared_with is not None and prepared_with == u_prev.tobytes() and not d.sample_rejected
        res = sim.step(u)
        clipped += not np.array_equal(res.u_applied, u)
        prepared_with = None if d.sample_rejected else res.u_applied.tobytes()
        x, u_prev = res.x, res.u_applied
    return trace, ctrl, expect_prepared, clipped, made


@needs_c
def test_closed_loop_with_preparation_is_bit_identical(planned):
    on, c_on, expect, clipped, made_on = drive(planned, True)
    off, c_off, _, _, made_off = drive(planned, False)
    assert on == off
    assert sum(t[3] for t in on) == 1  # the rejected sample
    assert any(t[1] >= 0 for t in on)  # the bank selected models (not only the nominal one)
    # every accepted sample after an accepted one came prepared, clipped inputs included
    assert clipped >= 2  # the two pushed out of the box (and any the QP's tolerance left outside)
    assert c_on.lookback.n_prepared == expect == len(on) - 3   # not the first step, not around the NaN
    assert made_on == [True] * (len(on) - 1)   # after every accepted step (not the NaN one)
    assert c_off.lookback.n_prepared == 0 and made_off == []   # off: no prediction is ever made


def test_prepare_next_is_a_no_op_without_preparation_work(planned):
    track, rl, lib = planned
    ctrl = build_controller(RaceSettings(controller="oracle"), {}, track, rl, lib)
    assert ctrl.prepare_next() is None


@needs_c
def test_prepare_next_before_a_step_or_twice_prepares_nothing_wrong(planned):
    track, rl, lib = planned
    settings = RaceSettings(controller="lla", bank_size=2000, window=3)
    ctrl = build_controller(settings, {"lookback": {"prepare_ahead": True}}, track, rl, lib)
    x0 = start_state(track)
    ctrl.reset(x0)
    made = count_prepares(ctrl.lookback)
    ctrl.prepare_next()  # no step yet: nothing to prepare
    assert made == []
    u = ctrl.step(Observation(t=0.0, x=x0, u_prev=np.zeros(2)))
    ctrl.prepare_next()
    assert made == [True]
    ctrl.prepare_next()  # the step's input was used: a second call prepares nothing
    assert made == [True]
    # the next step (with the input as the plant applies it) uses that one prediction
    x1 = x0 + np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
    ctrl.step(Observation(t=settings.dt, x=x1, u_prev=ORCA_LIMITS.clip(u, np.zeros(2), settings.dt)))
    assert ctrl.lookback.n_prepared == 1


def test_bench_config_suffix_sets_lookback_settings():
    from llampc.errors import LlampcInputError
    from llampc.experiments.bench import parse_config

    c = parse_config("lla-2e4/lookback.prepare_ahead=false,hpipm_tol=1e-6")
    assert c.bank_size == 20000 and c.lookback == (("prepare_ahead", False),) and c.mpc == (("hpipm_tol", 1e-6),)
    with pytest.raises(LlampcInputError, match="prepare_aheadd"):
        parse_config("lla-2e4/lookback.prepare_aheadd=false")
