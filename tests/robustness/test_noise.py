"""Sensor noise: seeded Gaussian noise on the observed state only (never on the plant), and LLA-MPC
still races with realistic noise (1 cm, 1 deg, 0.05 m/s, 0.1 rad/s)."""

import dataclasses
import math

import numpy as np
import pytest

from llampc.experiments.runner import RaceSettings, run_race

REALISTIC = [0.01, 0.01, math.radians(1.0), 0.05, 0.05, 0.1]
FAST = RaceSettings(track="oval", laps=1, bank_size=1000, scenario="constant", max_time=3.0)


def observed_and_plant(settings):
    seen = []
    res = run_race(settings, observe=lambda k, x: seen.append(x.copy()) or x)
    x_plant = np.column_stack([res.trace[c] for c in ("x", "y", "psi", "vx", "vy", "omega")])
    # the observation at step k is of the plant state after step k - 1 (k = 0: the start state)
    return np.array(seen)[1:len(x_plant)], x_plant[:-1], res


def test_noise_is_on_the_observation_only_with_the_given_std():
    sigma = np.array([0.02, 0.01, 0.03, 0.05, 0.04, 0.2])
    obs, plant, res = observed_and_plant(dataclasses.replace(FAST, controller="oracle", state_noise=list(sigma)))
    err = obs - plant
    n = len(err)
    assert n == 149
    # sample std within 4 standard errors of the given one, mean within 4 standard errors of 0
    std = err.std(axis=0, ddof=1)
    assert np.all(np.abs(std - sigma) < 4 * sigma / np.sqrt(2 * (n - 1))), std / sigma
    assert np.all(np.abs(err.mean(axis=0)) < 4 * sigma / np.sqrt(n))
    # the plant is not noisy: its heading integrates its yaw rate (noise of 0.03 rad would show)
    tr = res.trace
    dpsi = np.diff(tr["psi"]) - 0.02 * 0.5 * (tr["omega"][1:] + tr["omega"][:-1])
    assert np.max(np.abs(dpsi)) < 0.003
    obs0, plant0, _ = observed_and_plant(dataclasses.replace(FAST, controller="oracle", max_time=0.5))
    np.testing.assert_array_equal(obs0, plant0)              # no noise: the true state


def test_noise_is_seeded():
    s = dataclasses.replace(FAST, controller="nominal", state_noise=REALISTIC, max_time=0.4)
    a, b = run_race(s).trace, run_race(s).trace
    c = run_race(dataclasses.replace(s, seed=3)).trace
    np.testing.assert_array_equal(a["x"], b["x"])
    assert not np.array_equal(a["delta"], c["delta"])


@pytest.mark.parametrize("top_k", [1, 100])
def test_lla_races_with_realistic_noise(top_k):
    clean = run_race(dataclasses.replace(FAST, controller="lla", mu_top_k=top_k)).summary
    noisy = run_race(dataclasses.replace(FAST, controller="lla", mu_top_k=top_k, state_noise=REALISTIC)).summary
    assert noisy["end_reason"] == "time_limit" and noisy["violation_time_s"] <= 0.1
    assert noisy["mu_abs_error_mean"] < 0.2
    assert noisy["mean_deviation_m"] < clean["mean_deviation_m"] + 0.05


def test_the_estimator_is_on_with_noise_by_default_and_can_be_turned_off():
    s = dataclasses.replace(FAST, controller="oracle", state_noise=REALISTIC, max_time=0.4)
    assert run_race(s).summary["controller_info"]["estimator"] == "dynamic"
    assert "estimator" not in run_race(s, {"estimator": {"mode": "off"}}).summary["controller_info"]
    assert "estimator" not in run_race(dataclasses.replace(s, state_noise=None)).summary["controller_info"]


@pytest.mark.parametrize("toml,phrase", [
    ('[estimator]\nmode = "on"\n', "[estimator] mode = 'on' needs measurement_std"),
    ('[estimator]\nmode = "sometimes"\n', "[estimator]: EstimatorSettings.mode = 'sometimes': must be one of"),
    ('[estimator]\nprocess_std = [0.1, 0.1]\n', "process_std = [0.1, 0.1]: must be 6 finite"),
    ('[estimator]\nwindow = 3\n', "[estimator]: unknown key 'window'"),
])
def test_bad_estimator_config_is_one_line(cli_error, tmp_path, toml, phrase):
    cfg = tmp_path / "race.toml"
    cfg.write_text('track = "oval"\nlaps = 1\nmax_time = 0.2\nscenario = "constant"\n' + toml)
    msg = cli_error("race", "--config", cfg, "--out", tmp_path / "out", "--no-plots")
    assert phrase in msg, msg
