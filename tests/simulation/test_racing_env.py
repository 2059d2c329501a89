import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from llampc.errors import LlampcInputError
from llampc.simulation import ENV_ID, RacingEnv, register_env, scenario_from_name
from llampc.vehicle import ORCA, ORCA_LIMITS


# the action box is the input box by design, and the state is unbounded: the checker's advice only
@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space", "ignore:.*Box observation space m")
def test_env_passes_gymnasium_checker(circle):
    env = RacingEnv(track=circle, scenario="gradual", laps=1, max_time=5.0, init_noise=[0.01, 0.01, 0.02, 0, 0, 0])
    check_env(env, skip_render_check=True)


def test_spaces_and_step_contents(circle):
    env = RacingEnv(track=circle, scenario="sudden", laps=1, max_time=2.0)
    assert env.observation_space.shape == (6,) and env.observation_space.dtype == np.float64
    np.testing.assert_array_equal(env.action_space.low, ORCA_LIMITS.lower)
    np.testing.assert_array_equal(env.action_space.high, ORCA_LIMITS.upper)
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs, [circle.R, 0, np.pi / 2, 0.1, 0, 0], atol=1e-12)
    assert info["lap"] == 0 and info["mu_true"] == pytest.approx(ORCA.mu)
    obs, reward, terminated, truncated, info = env.step(np.array([0.5, 0.3]))
    assert set(info) >= {"progress", "lap", "on_track", "mu_true", "t"}
    assert reward == pytest.approx(info["progress"]) and info["progress"] > 0 and info["on_track"]
    np.testing.assert_allclose(info["u_applied"], [0.5, 0.1])  # steering-rate limited
    assert info["t"] == pytest.approx(0.02) and not terminated and not truncated


def test_truncation_at_time_limit_and_off_track_penalty(circle):
    env = RacingEnv(track=circle, laps=1, max_time=1.0, off_track_penalty=0.5)
    env.reset(options={"x0": [circle.R, 0, 0.0, 2.0, 0, 0]})  # pointing off the track
    rewards, infos, k = [], [], 0
    while True:
        obs, r, term, trunc, info = env.step([0.5, 0.0])
        rewards.append(r), infos.append(info)
        k += 1
        if term or trunc:
            break
    assert trunc and not term and k == 50
    off = [i for i, inf in enumerate(infos) if not inf["on_track"]]
    assert off and rewards[off[-1]] == pytest.approx(infos[off[-1]]["progress"] - 0.5)


def test_termination_after_laps(circle):
    env = RacingEnv(track=circle, laps=1, max_time=60.0)
    env.reset(options={"x0": [circle.R, 0, np.pi / 2, 1.0, 0, 0]})
    for _ in range(3000):
        _, _, term, trunc, info = env.step([0.25, np.arctan(ORCA.wheelbase / circle.R) * 1.15])
        if term or trunc:
            break
    assert term and info["lap"] == 1 and info["s"] >= circle.length


def test_seeded_reset_noise_is_reproducible(circle):
    env = RacingEnv(track=circle, init_noise=[0.01, 0.01, 0.01, 0.0, 0.0, 0.0])
    a, _ = env.reset(seed=42)
    b, _ = env.reset(seed=42)
    c, _ = env.reset(seed=43)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c) and a[3] == 0.1
    clean = RacingEnv(track=circle)
    np.testing.assert_array_equal(clean.reset(seed=1)[0], clean.reset(seed=2)[0])


def test_simulation_error_truncates(circle):
    env = RacingEnv(track=circle, dt=0.5, substeps=1, max_time=100.0)
    env.reset(options={"x0": [circle.R, 0, 0, 3.0, 0.5, 20.0]})
    for _ in range(50):
        _, _, term, trunc, info = env.step([1.0, 0.35])
        if trunc:
            break
    assert trunc and not term and "non-finite" in info["error"]


def test_registered_and_makeable(circle):
    register_env()  # idempotent
    register_env()
    assert ENV_ID in gym.registry
    env = gym.make(ENV_ID, track=circle, scenario=scenario_from_name("constant"), laps=1,
                   disable_env_checker=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6,)


def test_bad_arguments(circle):
    with pytest.raises(LlampcInputError):
        RacingEnv(track=circle, laps=0)
    with pytest.raises(LlampcInputError):
        RacingEnv(track=42)
    with pytest.raises(LlampcInputError):
        RacingEnv(track=circle, scenario=3.0)
