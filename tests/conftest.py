"""Shared fixtures. Track data of the paper lives in the shared data folder (``$LLAMPC_SHARED``, else
``../shared`` beside the checkout: :func:`llampc.tracks.shared_dir`), never copied here.

In CI (``CI=true``) a missing shared file is an error, not a skip. Property tests (hypothesis) draw
their examples deterministically, so the same suite runs the same examples on every machine."""

import os
from pathlib import Path

import pytest
from hypothesis import settings as hypothesis_settings

from llampc.tracks import SHARED_ENV, shared_dir

SHARED = shared_dir()

hypothesis_settings.register_profile("llampc", derandomize=True)
hypothesis_settings.load_profile("llampc")


def shared_path(*parts) -> Path:
    p = None if SHARED is None else SHARED.joinpath(*parts)
    if p is None or not p.exists():
        what = p if p is not None else f"the shared data folder (set {SHARED_ENV} or put shared/ beside the repository)"
        if os.environ.get("CI", "").lower() == "true":
            raise FileNotFoundError(f"CI needs {what}")
        pytest.skip(f"{what} not available")
    return p


@pytest.fixture
def ethz_csv() -> Path:
    return shared_path("tracks", "ethz.csv")


@pytest.fixture
def ethzmobil_csv() -> Path:
    return shared_path("tracks", "ethzmobil.csv")


@pytest.fixture
def shared():
    """``shared(*parts) -> Path`` inside the shared data folder (an error in CI when missing, else a skip)."""
    return shared_path


@pytest.fixture
def drive_recording_nmpc(monkeypatch):
    """``drive(ctrl, track, steps=12)``: the controller in closed loop with the nominal ORCA plant from
    the track's start; returns the parameters ``p`` the NMPC was given at each solve."""
    import numpy as np

    from llampc.control.controllers import Observation
    from llampc.simulation import Simulator, start_state
    from llampc.vehicle import ORCA, ORCA_LIMITS

    def drive(ctrl, track, steps: int = 12):
        used = []
        solve = ctrl.nmpc.solve
        monkeypatch.setattr(ctrl.nmpc, "solve", lambda *a, **kw: used.append(np.array(a[4])) or solve(*a, **kw))
        sim = Simulator(ORCA, ORCA_LIMITS, track=track)
        x = start_state(track)
        sim.reset(x)
        ctrl.reset(x)
        u_prev = np.zeros(2)
        for _ in range(steps):
            u = ctrl.step(Observation(t=sim.t, x=x, u_prev=u_prev))
            res = sim.step(u)
            x, u_prev = res.x, res.u_applied
        return used

    return drive
