"""LLA-MPC with bank refinement in a race, the spread column and the planner's mu_quantile (issue 15)."""

import numpy as np
import pytest

from llampc.errors import ConfigError
from llampc.experiments.runner import SPREAD_COLUMN, RaceSettings, load_config, run_race
from llampc.planning.raceline import centre_line
from llampc.planning.reference import Planner, PlannerSettings
from llampc.tracks import DEFAULT_TRACK, load_track

SHORT = dict(controller="lla", scenario="constant", laps=1, max_time=1.5, bank_size=2000)
REFINED = {"bank": {"prior": "paper"}, "refine": {"enabled": True, "start_samples": 10}}   # a short start


@pytest.fixture(scope="module")
def refined():
    return run_race(RaceSettings(seed=3, **{**SHORT, "max_time": 3.0}), REFINED)


def test_refined_race_records_the_spread(refined):
    tr, s = refined.trace, refined.summary
    assert SPREAD_COLUMN in tr and len(tr[SPREAD_COLUMN]) == len(tr["t"])
    std = tr[SPREAD_COLUMN]
    # the start (nominal model, the planner on mu0 = 1, no spread) ends once the fit is trusted
    k = int(np.argmax(tr["mu_est"] != 1.0))
    assert k > 10 and np.all(tr["mu_est"][:k] == 1.0) and np.all(np.isnan(std[:k]))
    assert np.all(np.isfinite(std[k:])) and np.all(std[k:] >= 0)
    assert s["mu_std_mean"] == pytest.approx(np.mean(std[np.isfinite(std)]))
    assert np.all(np.isfinite(tr["mu_est"]))


def test_refined_race_is_reproducible(refined):
    again = run_race(RaceSettings(seed=3, **{**SHORT, "max_time": 3.0}), REFINED)
    np.testing.assert_array_equal(again.trace["mu_est"], refined.trace["mu_est"])
    np.testing.assert_array_equal(again.trace["x"], refined.trace["x"])


def test_default_race_has_no_spread_column():
    r = run_race(RaceSettings(seed=3, **dict(SHORT, max_time=0.5)))
    assert SPREAD_COLUMN not in r.trace and r.summary["mu_std_mean"] is None


def test_refine_table_is_checked(tmp_path):
    f = tmp_path / "r.toml"
    f.write_text("[refine]\nenabled = true\nreserve = 2.0\n")
    with pytest.raises(ConfigError, match="reserve"):
        load_config(f)
    f.write_text('[bank]\nprior = "paper"\n[refine]\nenabled = true\n')
    _, tables = load_config(f)
    assert tables["refine"] == {"enabled": True}


class ConstantLibrary:
    def __init__(self, K, v):
        self.K, self.v = K, v

    def speed(self, mu):
        return np.full(self.K, self.v * mu)


def test_planner_plans_on_the_quantile():
    track = load_track(DEFAULT_TRACK)
    rl = centre_line(track.centre, step=0.04)
    x = np.r_[rl.xy[10], 0, 1, 0, 0]

    def ref(q, mu, std=float("nan")):
        pl = Planner(rl, ConstantLibrary(len(rl.s), 2.0), track, 20, 0.02, PlannerSettings(mu_quantile=q))
        return pl.reference(x, mu, std) if np.isfinite(std) else pl.reference(x, mu)

    np.testing.assert_array_equal(ref(0.5, 0.8, 0.1).v, ref(0.5, 0.8).v)
    np.testing.assert_allclose(ref(0.1, 0.8, 0.1).v, ref(0.5, 0.8 - 1.2815515655446004 * 0.1).v, rtol=1e-12)
    np.testing.assert_array_equal(ref(0.1, 0.8).v, ref(0.5, 0.8).v)  # no spread: plans on mu
    with pytest.raises(ConfigError, match="mu_quantile"):
        PlannerSettings(mu_quantile=1.0)


def test_the_fit_peak_drop_test_follows_a_noise_free_drop_sooner():
    """``[refine] peak_drop = "always"`` (the default): without noise too, a sudden drop moves the
    refined estimate sooner than the fit's own change test alone ("noisy"), and at constant grip
    before it the estimate is the same (no false detection)."""
    s = RaceSettings(track="oval", controller="lla", scenario="sudden", laps=2, bank_size=2000, seed=0)
    err, est = {}, {}
    for mode in ("always", "noisy"):
        tr = run_race(s, {"bank": {"prior": "paper"}, "refine": {"enabled": True, "peak_drop": mode}}).trace
        mt, me = np.asarray(tr["mu_true"]), np.asarray(tr["mu_est"])
        k0 = int(np.argmax(mt < mt[0] - 1e-9))  # the drop starts
        assert k0 > 100
        err[mode], est[mode] = np.abs(me - mt)[k0:k0 + 20].mean(), me[:k0]
    np.testing.assert_array_equal(est["always"], est["noisy"])
    assert err["always"] < 0.85 * err["noisy"]


def test_the_banks_drop_detector_on_the_fit_follows_a_sudden_drop_sooner():
    """``[refine] bank_drop = true``: the look-back's drop detector also holds the refined estimate, so
    a sudden drop moves it sooner than the fit's own tests; before the drop nothing changes."""
    s = RaceSettings(track="oval", controller="lla", scenario="sudden", laps=2, bank_size=20000, seed=0)
    err, est = {}, {}
    for on in (True, False):
        tr = run_race(s, {"refine": {"enabled": True, "start_model": "bank", "bank_drop": on}}).trace
        mt, me = np.asarray(tr["mu_true"]), np.asarray(tr["mu_est"])
        k0 = int(np.argmax(mt < mt[0] - 1e-9))  # the drop starts
        assert k0 > 100
        err[on], est[on] = np.abs(me - mt)[k0:k0 + 20].mean(), me[:k0]
    np.testing.assert_array_equal(est[True], est[False])
    assert err[True] < 0.85 * err[False]
