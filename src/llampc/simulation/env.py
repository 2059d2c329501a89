"""Gymnasium environment: the plant on a track under a friction scenario.

``RacingEnv(track="ethz", scenario="paper-exp1", laps=3)``; also ``gymnasium.make("llampc/Racing-v0",
...)`` once :mod:`llampc.simulation` is imported.

* observation: the state ``[x, y, psi, vx, vy, omega]`` (``Box`` float64 ``(6,)``, unbounded);
* action: ``[d, delta]`` within the input box (``Box`` with :class:`~llampc.vehicle.InputLimits`
  bounds); the plant further limits the steering rate and reports the applied input in ``info``;
* reward: progress along the centre line over the step [m] minus ``off_track_penalty`` when the
  car ends the step off the track;
* terminated when ``laps`` laps are completed; truncated at ``max_time`` [s] or when the
  integration fails (:class:`~llampc.simulation.SimulationError`, message in ``info["error"]``);
* info: ``progress, s, lap, on_track, mu_true, t, u_applied``.

Reset is deterministic (the track's start state at ``v0``) unless ``init_noise`` (standard
deviations of the 6 state components) is given: the noise is then drawn from the env's seeded
generator (``reset(seed=...)``). ``reset(options={"x0": [...]})`` starts from a given state.
"""

from __future__ import annotations

from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..errors import LlampcInputError
from ..vehicle import NX, ORCA, ORCA_LIMITS, InputLimits, VehicleParams
from .friction import FrictionSchedule, scenario_from_config, scenario_from_name
from .plant import SimulationError, Simulator, start_state

ENV_ID = "llampc/Racing-v0"


def _resolve_track(track):
    if isinstance(track, str):
        from ..tracks import load_track

        return load_track(track)
    if track is None or not hasattr(track, "project"):
        raise LlampcInputError(f"track must be a Track or a track name/path, got {track!r}")
    return track


def _resolve_scenario(scenario, track_name: str) -> FrictionSchedule:
    if scenario is None:
        return FrictionSchedule(name="constant")
    if isinstance(scenario, FrictionSchedule):
        return scenario
    if isinstance(scenario, str):
        return scenario_from_name(scenario, track_name)
    if isinstance(scenario, Mapping):
        return scenario_from_config(scenario)
    raise LlampcInputError(f"scenario must be a name, a [scenario] table or a FrictionSchedule, got {scenario!r}")


class RacingEnv(gym.Env):
    """Race ``laps`` laps of ``track`` under ``scenario`` (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, track="ethz", scenario=None, laps: int = 3, max_time: float = 60.0,
                 params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS, dt: float = 0.02,
                 substeps: int = 10, v0: float = 0.1, off_track_penalty: float = 0.05,
                 init_noise=None, backend: str = "casadi"):
        if not (isinstance(laps, int) and laps >= 1):
            raise LlampcInputError(f"laps must be an integer >= 1, got {laps!r}")
        if not (max_time > 0):
            raise LlampcInputError(f"max_time must be > 0 s, got {max_time!r}")
        self.track = _resolve_track(track)
        self.schedule = _resolve_scenario(scenario, getattr(self.track, "name", ""))
        self.laps, self.max_time, self.v0 = laps, float(max_time), float(v0)
        self.off_track_penalty = float(off_track_penalty)
        self.init_noise = None if init_noise is None else np.broadcast_to(np.asarray(init_noise, float), (NX,)).copy()
        if self.init_noise is not None and np.any(self.init_noise < 0):
            raise LlampcInputError("init_noise must be >= 0 (standard deviations of the 6 states)")
        self.sim = Simulator(params=params, limits=limits, schedule=self.schedule, track=self.track, dt=dt,
                             substeps=substeps, backend=backend)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(NX,), dtype=np.float64)
        self.action_space = spaces.Box(limits.lower, limits.upper, dtype=np.float64)
        self._x0 = start_state(self.track, self.v0)

    def _info(self, progress=0.0, on_track=True, u_applied=None) -> dict[str, Any]:
        return {"progress": float(progress), "s": float(self.sim.s), "lap": int(self.sim.lap),
                "on_track": bool(on_track), "mu_true": float(self.sim.true_mu()), "t": float(self.sim.t),
                "u_applied": np.zeros(2) if u_applied is None else np.asarray(u_applied, float)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        x0 = np.array(options.get("x0", self._x0), dtype=float)
        if self.init_noise is not None:
            x0 = x0 + self.np_random.normal(0.0, 1.0, NX) * self.init_noise
        obs = self.sim.reset(x0)
        self._done = False
        return obs, self._info()

    def step(self, action):
        if getattr(self, "_done", None) is None:
            raise RuntimeError("call reset() before step()")
        try:
            r = self.sim.step(np.asarray(action, float))
        except SimulationError as e:
            info = self._info(on_track=False)
            info["error"] = str(e)
            self._done = True
            return self.sim.x, -self.off_track_penalty, False, True, info
        reward = r.progress - (0.0 if r.on_track else self.off_track_penalty)
        terminated = r.lap >= self.laps
        truncated = (not terminated) and r.t >= self.max_time - 1e-9
        info = self._info(r.progress, r.on_track, r.u_applied)
        info["mu_true"] = r.mu_true  # grip over the step just taken
        return r.x, float(reward), bool(terminated), bool(truncated), info


def register_env() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="llampc.simulation.env:RacingEnv")
