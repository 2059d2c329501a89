"""The Gymnasium env on the CommonRoad multibody plant (``plant="commonroad-mb"``, optional extra)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from llampc.errors import LlampcInputError
from llampc.simulation import ENV_ID, RacingEnv
from llampc.simulation.env import PLANT_DEFAULTS
from llampc.tracks import load_track
from llampc.vehicle.presets import FULLSIZE, get_preset

pytest.importorskip("vehiclemodels")


@pytest.fixture(scope="module")
def circuit(tmp_path_factory):
    """A 237 m full-size oval: two 40 m straights, two half circles of radius 25 m, 12 m wide."""
    n, m, r = 20, int(np.pi * 25.0 / 2.0), 25.0
    a = np.pi * np.arange(m) / m
    xs = np.r_[-20 + 2.0 * np.arange(n), 20 + r * np.sin(a), 20 - 2.0 * np.arange(n), -20 - r * np.sin(a)]
    ys = np.r_[np.full(n, -r), -r * np.cos(a), np.full(n, r), r * np.cos(a)]
    p = tmp_path_factory.mktemp("circuit") / "oval.csv"
    np.savetxt(p, np.c_[xs, ys, np.full(xs.size, 6.0), np.full(xs.size, 6.0)], fmt="%.4f", delimiter=",",
               header="x_m,y_m,w_tr_right_m,w_tr_left_m")
    return load_track(str(p))


def _steer(obs) -> float:
    """Keep the centre line: the track observation's lateral offset and heading error, plus the
    curvature ahead times the full-size car's wheelbase."""
    n, epsi, kappa = obs[1], obs[2], obs[4]
    return float(np.clip(-0.05 * n - 0.8 * epsi + 2.7 * kappa, -0.3, 0.3))


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space", "ignore:.*Box observation space m")
def test_multibody_env_passes_the_gymnasium_checker(circuit):
    env = RacingEnv(plant="commonroad-mb", track=circuit, laps=1, max_time=2.0, observation="track")
    check_env(env, skip_render_check=True)


def test_multibody_env_drives_the_full_size_car_under_a_falling_grip(circuit):
    sched = {"kind": "linear", "onset": "t>=0.5", "duration": 1.0, "factor": 0.6}
    env = RacingEnv(plant="commonroad-mb", track=circuit, scenario=sched, laps=1, max_time=30.0,
                    observation="track")
    lim = get_preset("fullsize").limits
    np.testing.assert_array_equal(env.action_space.low, lim.lower)
    np.testing.assert_array_equal(env.action_space.high, lim.upper)
    obs, info = env.reset(seed=0)
    assert obs[-3] == pytest.approx(PLANT_DEFAULTS["commonroad-mb"]["v0"])  # a rolling start
    assert info["mu_true"] == pytest.approx(FULLSIZE.mu)
    s0, total, on = info["s"], 0.0, []
    for _ in range(150):  # 3 s
        obs, reward, terminated, truncated, info = env.step([0.3, _steer(obs)])
        total += reward
        on.append(info["on_track"])
        assert not (terminated or truncated)
    assert all(on) and obs[-3] > PLANT_DEFAULTS["commonroad-mb"]["v0"] + 3.0  # it accelerates, on the track
    assert total == pytest.approx(info["s"] - s0, abs=1e-6)  # reward = progress on the track
    obs, _ = env.reset()
    for _ in range(100):
        obs, *_, info = env.step([0.0, _steer(obs)])
    assert info["mu_true"] == pytest.approx(0.6 * FULLSIZE.mu)


def test_multibody_env_from_gymnasium_make_and_bad_plant(circuit):
    env = gym.make(ENV_ID, plant="commonroad-mb", track=circuit, laps=1, max_time=1.0)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (6,) and env.unwrapped.plant == "commonroad-mb"
    obs, reward, *_ = env.step(np.zeros(2))
    assert reward > 0.0  # rolls on
    with pytest.raises(LlampcInputError, match="plant must be one of"):
        RacingEnv(plant="carla", track=circuit)
