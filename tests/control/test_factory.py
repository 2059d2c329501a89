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
