import pytest

from llampc.control.factory import build_controller
from llampc.experiments.runner import RaceSettings
from llampc.planning import plan_track
from llampc.tracks import load_track


@pytest.fixture(scope="module")
def planned():
    track = load_track("oval")
    return (track,) + tuple(plan_track(track))


@pytest.mark.parametrize("substeps", [1, 2])
def test_bank_and_nmpc_share_the_integrator(planned, substeps):
    track, rl, lib = planned
    ctrl = build_controller(RaceSettings(controller="lla", bank_size=50), {"lookback": {"substeps": substeps}},
                            track, rl, lib)
    assert ctrl.nmpc.model.substeps == substeps
    assert ctrl.lookback.kernel.substeps == substeps


def test_friction_estimator_k_is_capped_by_the_bank(planned):
    track, rl, lib = planned
    ctrl = build_controller(RaceSettings(controller="lla", bank_size=50, mu_top_k=50), {}, track, rl, lib)
    assert ctrl.estimator.K == 50


@pytest.mark.parametrize("k, mean", [(1, None), (7, None), (7, "arithmetic")])
def test_mpc_model_is_the_mean_of_the_k_best_models(planned, k, mean, drive_recording_nmpc):
    """With model_top_k = K the NMPC gets the mean theta of the window's K best models (K = 1: the
    selected model, the paper's choice): by default the tyre factors' geometric mean."""
    import numpy as np

    track, rl, lib = planned
    # the window's own mean: not scaled to the estimate, not corrected locally ([lookback] mu_correct)
    tables = {"lookback": {"model_friction": "window", "mu_correct": "off"}}
    if mean is not None:
        tables["lookback"]["model_mean"] = mean
    ctrl = build_controller(RaceSettings(controller="lla", bank_size=300, model_top_k=k, window=5), tables,
                            track, rl, lib)
    used = drive_recording_nmpc(ctrl, track)
    best = ctrl.lookback.best_k(k)
    assert len(best) == k
    theta = ctrl.lookback.bank.theta[best]
    if mean == "arithmetic" or k == 1:
        np.testing.assert_array_equal(used[-1], theta.mean(axis=0))
    else:  # Bf .. Dr in log, the resistances Cr0, Cr2 plainly
        np.testing.assert_allclose(used[-1], np.r_[np.exp(np.log(theta[:, :6]).mean(axis=0)), theta[:, 6:].mean(axis=0)],
                                   rtol=1e-14)
        assert not np.allclose(used[-1][:6], theta[:, :6].mean(axis=0), rtol=1e-9, atol=0)
    if k == 1:
        np.testing.assert_array_equal(used[-1], ctrl.lookback.bank.theta[ctrl.lookback.best])
