import re

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from llampc.errors import LlampcInputError
from llampc.experiments.runner import RaceSettings
from llampc.simulation import ENV_ID, RacingEnv, register_env, scenario_from_name
from llampc.simulation import env as env_module
from llampc.tracks import DEFAULT_TRACK, SHARED_ENV, load_track
from llampc.vehicle import ORCA, ORCA_LIMITS

# the action box is the input box by design, and the state is unbounded: the checker's advice only
CHECKER_ADVICE = ("ignore:.*symmetric and normalized space", "ignore:.*Box observation space m")


@pytest.fixture(scope="module")
def oval():
    return load_track("oval")


@pytest.mark.filterwarnings(*CHECKER_ADVICE)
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
    # the open-loop steering drifts outwards, off the 0.4 m wide circle after 4 s: no off-track limit
    env = RacingEnv(track=circle, laps=1, max_time=60.0, max_off_track_time=0.0)
    env.reset(options={"x0": [circle.R, 0, np.pi / 2, 1.0, 0, 0]})
    for _ in range(3000):
        _, _, term, trunc, info = env.step([0.25, np.arctan(ORCA.wheelbase / circle.R) * 1.15])
        if term or trunc:
            break
    assert term and info["lap"] == 1 and info["s"] >= circle.length and info["end_reason"] == "laps_completed"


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
    with pytest.raises(LlampcInputError, match="observation must be one of state, track"):
        RacingEnv(track=circle, observation="pixels")
    with pytest.raises(LlampcInputError, match="needs a track with curvature"):
        RacingEnv(track=circle, observation="track")  # the analytic circle has no curvature()
    with pytest.raises(LlampcInputError, match="lookahead"):
        RacingEnv(track=circle, lookahead=[-1.0])
    with pytest.raises(LlampcInputError, match="max_spin_time"):
        RacingEnv(track=circle, max_spin_time=float("nan"))
    with pytest.raises(LlampcInputError, match="render_mode"):
        RacingEnv(track=circle, render_mode="human")


# ---- defaults work out of the box -----------------------------------------------------------------
def test_defaults_race_the_builtin_track_without_shared_data(monkeypatch, tmp_path):
    monkeypatch.setenv(SHARED_ENV, str(tmp_path))            # no paper data anywhere
    env = RacingEnv()
    assert env.track.name == DEFAULT_TRACK
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6,) and env.step(env.action_space.sample())[0].shape == (6,)


def test_the_module_docstring_example_runs():
    examples = re.findall(r"``(RacingEnv\([^`]*\))``", env_module.__doc__)
    runnable = [e for e in examples if "path/to" not in e]
    assert runnable, env_module.__doc__
    for example in runnable:
        env = eval(example, {"RacingEnv": RacingEnv})
        assert isinstance(env, RacingEnv) and env.reset(seed=0)[0].shape == (6,)


# ---- the race runner's episode end ---------------------------------------------------------------
def test_episode_limits_are_the_race_runners_defaults(circle):
    race = RaceSettings()
    env = RacingEnv(track=circle)
    assert env.race_end.max_off_track_time == race.max_off_track_time == env_module.MAX_OFF_TRACK_TIME_S
    assert env.race_end.max_spin_time == race.max_spin_time == env_module.MAX_SPIN_TIME_S
    assert (env_module.STUCK_TIME_S, env_module.STUCK_PROGRESS_M) == (3.0, 0.05)  # run_race's stuck rule


def _run(env, action, n=10_000):
    for k in range(1, n + 1):
        obs, r, term, trunc, info = env.step(action)
        if term or trunc:
            return k, term, trunc, info
    raise AssertionError("the episode did not end")


def test_off_track_too_long_terminates(oval):
    env = RacingEnv(track=oval, max_off_track_time=0.5, max_time=30.0)
    x0 = [0.0, 0.0, -np.pi / 3, 0.8, 0, 0]               # steering off the track at the start line
    env.reset(options={"x0": x0})
    first_off = None
    for _ in range(500):
        _, _, term, trunc, info = env.step([0.1, 0.0])
        if first_off is None and not info["on_track"]:
            first_off = info["t"]
        if term or trunc:
            break
    assert term and not trunc and info["end_reason"] == "off_track" and not info["on_track"]
    assert info["t"] - first_off == pytest.approx(0.5, abs=1e-9)   # the first step off counts in full


def test_facing_backwards_too_long_terminates(oval):
    env = RacingEnv(track=oval, max_time=30.0)
    env.reset(options={"x0": [0.0, 0.0, np.pi, 0.0, 0, 0]})   # on the start line, the wrong way
    k, term, trunc, info = _run(env, [0.0, 0.0])
    assert term and info["end_reason"] == "spun" and info["on_track"]
    assert info["t"] == pytest.approx(env_module.MAX_SPIN_TIME_S, abs=0.021)


def test_stuck_truncates_and_limits_can_be_disabled(oval):
    env = RacingEnv(track=oval, max_time=30.0)
    env.reset(options={"x0": [0.0, 0.0, 0.0, 0.0, 0, 0]})     # standing still, facing the right way
    k, term, trunc, info = _run(env, [0.0, 0.0])
    assert trunc and not term and info["end_reason"] == "stuck"
    assert env_module.STUCK_TIME_S < info["t"] <= env_module.STUCK_TIME_S + 0.021
    free = RacingEnv(track=oval, max_time=2.0, max_spin_time=0.0)
    free.reset(options={"x0": [0.0, 0.0, np.pi, 0.0, 0, 0]})
    k, term, trunc, info = _run(free, [0.0, 0.0])
    assert trunc and info["end_reason"] == "time_limit" and k == 100


def test_random_actions_cannot_sit_off_the_track_forever(oval):
    env = RacingEnv(track=oval, max_time=120.0)
    env.action_space.seed(3)
    for seed in range(3):
        env.reset(seed=seed)
        k, term, trunc, info = _run_random(env)
        assert info["end_reason"] in ("off_track", "spun", "stuck") and info["t"] < 20.0, info


def _run_random(env):
    for k in range(1, 100_000):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        if term or trunc:
            return k, term, trunc, info
    raise AssertionError("the episode did not end")


# ---- the track-relative observation ----------------------------------------------------------------
def test_track_observation_contents_and_bounds(oval):
    env = RacingEnv(track=oval, observation="track", lookahead=[0.0, 1.0, 4.0])
    space = env.observation_space
    assert space.shape == (9,)
    np.testing.assert_array_equal(space.low[:3], [0.0, -np.inf, -np.pi])
    np.testing.assert_array_equal(space.high[:3], [oval.length, np.inf, np.pi])
    s0 = 0.5                                                  # on the first straight, 0.1 m left, 0.2 rad
    xy, heading, _, _ = oval.interpolate(s0)
    nrm = oval.normal(s0)
    x0 = [*(xy + 0.1 * nrm), heading + 0.2, 0.7, 0.05, 0.3]
    obs, _ = env.reset(options={"x0": x0})
    assert obs in space
    np.testing.assert_allclose(obs[:3], [s0, 0.1, 0.2], atol=1e-9)
    np.testing.assert_allclose(obs[3:6], oval.curvature(s0 + np.array([0.0, 1.0, 4.0])))
    assert abs(obs[3]) < 1e-9 and obs[5] == pytest.approx(1 / 0.9, rel=0.01)   # straight here, the bend ahead
    np.testing.assert_array_equal(obs[6:], [0.7, 0.05, 0.3])
    obs2, reward, *_ , info = env.step([0.3, 0.0])
    assert obs2 in space and obs2[0] - obs[0] == pytest.approx(info["progress"], rel=1e-6)
    assert reward == pytest.approx(info["progress"])          # the reward of the default observation


def test_track_observation_wraps_at_the_start_line(oval):
    env = RacingEnv(track=oval, observation="track")
    xy, heading, _, _ = oval.interpolate(oval.length - 0.05)
    obs, _ = env.reset(options={"x0": [*xy, heading, 1.0, 0, 0]})
    assert obs[0] == pytest.approx(oval.length - 0.05, abs=1e-9)
    for _ in range(10):
        obs, *_ = env.step([0.2, 0.0])
        assert obs in env.observation_space
    assert 0.0 < obs[0] < 0.5 and abs(obs[1]) < 0.05 and abs(obs[2]) < 0.05


def test_vectorised_envs_with_the_track_observation(oval):
    envs = gym.vector.SyncVectorEnv([lambda: RacingEnv(track=oval, observation="track", max_time=1.0)] * 2)
    obs, _ = envs.reset(seed=[0, 1])
    assert obs.shape == (2, 10)
    envs.action_space.seed(0)
    ends = 0
    for _ in range(60):
        obs, reward, term, trunc, info = envs.step(envs.action_space.sample())
        assert obs.shape == (2, 10) and reward.shape == (2,) and np.all(np.isfinite(obs))
        ends += int(np.sum(term | trunc))
    assert ends == 2                                         # both hit the 1 s limit (50 steps), then reset
    envs.close()


# ---- rendering --------------------------------------------------------------------------------------
@pytest.mark.filterwarnings(*CHECKER_ADVICE)
@pytest.mark.parametrize("observation", ["state", "track"])
def test_env_passes_gymnasium_checker_with_rendering(oval, observation):
    register_env()
    env = gym.make(ENV_ID, track=oval, laps=1, max_time=5.0, observation=observation, render_mode="rgb_array",
                   disable_env_checker=True)
    assert "rgb_array" in env.metadata["render_modes"] and env.metadata["render_fps"] == pytest.approx(50)
    check_env(env.unwrapped)


def _red_centre(frame):
    """Mean ``(row, column)`` of the red (car) pixels."""
    return np.argwhere((frame[..., 0] > 180) & (frame[..., 1] < 90) & (frame[..., 2] < 90)).mean(axis=0)


def _blue_pixels(frame):
    """Number of blue (path) pixels."""
    return int(np.sum((frame[..., 2] > 150) & (frame[..., 0] < 80)))


def test_rgb_array_frames_show_the_car_moving(oval):
    env = RacingEnv(track=oval, render_mode="rgb_array")
    env.reset(seed=0)
    a = env.render()
    assert a.shape == (480, 480, 3) and a.dtype == np.uint8
    for _ in range(40):
        env.step([0.4, 0.0])
    b = env.render()
    assert np.sum(a < 128) > 1000                              # the borders are drawn
    assert _red_centre(b)[1] > _red_centre(a)[1] + 20        # the car moved right (east) along the straight
    assert _blue_pixels(a) == 0 and _blue_pixels(b) > 30      # the path behind it is drawn
    assert RacingEnv(track=oval).render() is None             # no render mode: nothing
    env.close()
