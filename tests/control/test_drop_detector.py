"""LLA-MPC's friction-drop detector: built from the look-back's settings, on by default."""

import numpy as np

from llampc.adaptation import FrictionEstimator, LookBack, sample_bank
from llampc.adaptation.friction import DropDetector
from llampc.control.controllers import LLAController


def _controller(**lookback):
    look = LookBack(sample_bank(50, None, np.random.default_rng(0)), backend="numpy32", **lookback)
    return LLAController(None, None, look, FrictionEstimator(gamma=0.6, K=7))


def test_the_detector_follows_the_lookback_settings():
    ctrl = _controller()
    assert isinstance(ctrl.drop, DropDetector) and ctrl.drop.K == 7  # on by default, K of the estimator
    s = ctrl.lookback.settings
    assert (ctrl.drop.window, ctrl.drop.threshold, ctrl.drop.z, ctrl.drop.hold) == (
        s.drop_samples, s.drop_threshold, s.drop_z, s.drop_hold)
    assert ctrl.drop.window < ctrl.lookback.window
    assert _controller(drop_samples=0).drop is None  # off: the look-back alone, as before the detector
    assert _controller(window=2, drop_samples=2).drop is None
