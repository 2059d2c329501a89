"""Gymnasium environment: the plant on a track under a friction scenario.

``RacingEnv(track="switchback", scenario="paper-exp1", laps=3)``; ``RacingEnv()`` races the default
built-in track (:data:`llampc.tracks.DEFAULT_TRACK`) at constant friction. A paper track is passed as
its CSV file, ``RacingEnv(track="path/to/ethz.csv", scenario="paper-exp1")``, or by name when the
shared data folder holds it (:func:`llampc.tracks.shared_dir`). Also
``gymnasium.make("llampc/Racing-v0", ...)`` once :mod:`llampc.simulation` is imported.

``RacingEnv(plant="commonroad-mb", track="path/to/Norisring.csv", scenario="linear-decay")`` drives the
full-size car of the CommonRoad multibody plant (optional extra ``highfidelity``) instead of the
1:43 ORCA car (``plant="orca"``, the default), with the same observation, reward and episode end.

The observation, action, reward, episode end and ``render`` are documented in :class:`RacingEnv`.
Reset is deterministic (the track's start state at ``v0``) unless ``init_noise`` (standard
deviations of the 6 state components) is given: the noise is then drawn from the env's seeded
generator (``reset(seed=...)``). ``reset(options={"x0": [...]})`` starts from a given state.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..errors import LlampcInputError
from ..vehicle import NX, ORCA, ORCA_LIMITS, InputLimits, VehicleParams
from .friction import FrictionSchedule, scenario_from_config, scenario_from_name
from .plant import SimulationError, Simulator, start_state

ENV_ID = "llampc/Racing-v0"
PLANT_DEFAULTS = {"orca": {"v0": 0.1, "substeps": 10}, "commonroad-mb": {"v0": 5.0, "substeps": 4}}
"""Start speed [m/s] and integration sub-steps per period of each plant when not given: the
multibody tyres are singular at rest (a rolling start, as the race runner's), and the race's
sub-steps of each plant."""

# The race runner's end-of-race rules (llampc.experiments.runner.run_race, RaceSettings defaults; a
# test checks they agree). They live here because simulation/ must not import experiments/.
MAX_OFF_TRACK_TIME_S = 5.0
"""Off the track for longer than this without a break ends the episode (``RaceSettings`` default) [s]."""
MAX_SPIN_TIME_S = 1.0
"""Facing more than 90 deg away from the track direction for longer than this ends it [s]."""
STUCK_TIME_S = 3.0
"""No progress of more than :data:`STUCK_PROGRESS_M` for longer than this ends it (stuck) [s]."""
STUCK_PROGRESS_M = 0.05
"""Progress along the centre line that counts as moving on [m]."""

OBSERVATIONS = ("state", "track")
"""Observation kinds of :class:`RacingEnv`."""
DEFAULT_LOOKAHEAD_M = (0.0, 0.5, 1.0, 2.0)
"""Distances ahead of the car at which the track observation gives the centre line's curvature [m]."""
RENDER_SIZE_PX = 480
"""Width and height of a rendered frame [px]."""
RENDER_PATH_S = 3.0
"""The rendered path is the last this many seconds [s]."""


class RaceEnd:
    """The race runner's rules for ending a race early, step by step: ``update`` returns
    ``"stuck"``, ``"off_track"``, ``"spun"`` or ``None`` (in that order of precedence).

    * stuck: no progress of more than ``stuck_progress`` [m] for longer than ``stuck_time`` [s];
    * off_track: off the track for longer than ``max_off_track_time`` [s] without a break (0 = never);
    * spun: heading more than 90 deg away from the centre line's direction at the car's progress
      for longer than ``max_spin_time`` [s] (0 = never).

    A run of off-track (or backwards) steps counts from the start of its first step (``t - dt``).
    """

    def __init__(self, track, dt: float, max_off_track_time: float = MAX_OFF_TRACK_TIME_S,
                 max_spin_time: float = MAX_SPIN_TIME_S, stuck_time: float = STUCK_TIME_S,
                 stuck_progress: float = STUCK_PROGRESS_M):
        for name, v in (("max_off_track_time", max_off_track_time), ("max_spin_time", max_spin_time),
                        ("stuck_time", stuck_time), ("stuck_progress", stuck_progress)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise LlampcInputError(f"{name} must be a finite number >= 0, got {v!r}")
        self.track, self.dt = track, float(dt)
        self.max_off_track_time, self.max_spin_time = float(max_off_track_time), float(max_spin_time)
        self.stuck_time, self.stuck_progress = float(stuck_time), float(stuck_progress)
        self.reset()

    def reset(self, t: float = 0.0, s: float = 0.0) -> None:
        """Start a race at time ``t`` [s] and unwrapped progress ``s`` [m]."""
        self._progress_t, self._progress_s = float(t), float(s)
        self._off_since = self._spin_since = None

    def update(self, t: float, s: float, psi: float, on_track: bool) -> str | None:
        """After a step ending at ``t`` [s] with progress ``s`` [m], heading ``psi`` [rad] and
        ``on_track``: the reason the race ends now, or ``None``."""
        if s > self._progress_s + self.stuck_progress:
            self._progress_t, self._progress_s = t, s
        elif t - self._progress_t > self.stuck_time:
            return "stuck"
        self._off_since = None if on_track else (t - self.dt if self._off_since is None else self._off_since)
        if self.max_off_track_time > 0 and self._off_since is not None \
                and t - self._off_since > self.max_off_track_time + 1e-9:
            return "off_track"
        heading = float(self.track.interpolate(np.array(s))[1])
        backwards = abs(math.remainder(float(psi) - heading, 2 * math.pi)) > math.pi / 2
        self._spin_since = None if not backwards else (t - self.dt if self._spin_since is None else self._spin_since)
        if self.max_spin_time > 0 and self._spin_since is not None \
                and t - self._spin_since > self.max_spin_time + 1e-9:
            return "spun"
        return None


def _resolve_track(track):
    if track is None or isinstance(track, str):
        from ..tracks import DEFAULT_TRACK, load_track

        return load_track(track or DEFAULT_TRACK)
    if not hasattr(track, "project"):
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


def _check_lookahead(lookahead) -> np.ndarray:
    d = np.asarray(lookahead, dtype=float).reshape(-1)
    if not (1 <= len(d) <= 50 and np.all(np.isfinite(d)) and np.all(d >= 0)):
        raise LlampcInputError(f"lookahead must be 1 to 50 finite distances >= 0 [m], got {lookahead!r}")
    return d


class RacingEnv(gym.Env):
    """Race ``laps`` laps of ``track`` (a :class:`~llampc.tracks.Track`, a track name or CSV path;
    ``None``: the default built-in track) under ``scenario`` (``None``: constant friction).

    **Observation** (``observation=``):

    * ``"state"`` (default): the state ``[x, y, psi, vx, vy, omega]`` [m, m, rad, m/s, m/s, rad/s],
      ``Box`` float64 ``(6,)``, unbounded;
    * ``"track"``: where the car is on the track, ``Box`` float64 ``(6 + K,)`` for ``K`` look-ahead
      distances ``lookahead`` (default :data:`DEFAULT_LOOKAHEAD_M`):
      ``[s, n, epsi, kappa_1 .. kappa_K, vx, vy, omega]`` with ``s`` [m] the arc length of the car's
      projection onto the centre line, in ``[0, length]``; ``n`` [m] the lateral offset (> 0 left of
      the centre line), unbounded; ``epsi`` [rad] the heading error ``psi`` minus the centre line's
      heading at ``s``, in ``[-pi, pi]``; ``kappa_i`` [1/m] the centre line's signed curvature (> 0
      turning left) at ``s + lookahead[i]``, unbounded; ``vx, vy`` [m/s], ``omega`` [rad/s] as in the
      state, unbounded. Needs a track with ``curvature(s)`` (every :class:`~llampc.tracks.Track`).

    **Action**: ``[d, delta]`` within the input box (``Box`` with :class:`~llampc.vehicle.InputLimits`
    bounds); the plant further limits the steering rate and reports the applied input in ``info``.

    **Plant** (``plant=``): ``"orca"`` (default: the 1:43 car of ``params``, ``limits``, integrated by
    ``backend``) or ``"commonroad-mb"`` (the full-size car of the CommonRoad multibody model with the
    ``fullsize`` vehicle preset's input limits; ``params``, ``limits`` and ``backend`` do not apply).
    ``v0`` and ``substeps`` default to :data:`PLANT_DEFAULTS` of the plant.

    **Reward** (both observations): the progress along the centre line over the step [m] (negative
    when driving backwards) minus ``off_track_penalty`` when the car ends the step off the track.

    **Episode end**, the race runner's rules (:class:`RaceEnd`, ``info["end_reason"]`` on the last
    step): *terminated* when ``laps`` laps are completed (``"laps_completed"``), after more than
    ``max_off_track_time`` [s] off the track (``"off_track"``) or more than ``max_spin_time`` [s]
    facing backwards (``"spun"``; 0 disables either); *truncated* after :data:`STUCK_TIME_S` without
    progress (``"stuck"``), at ``max_time`` [s] (``"time_limit"``), or when the integration fails
    (``"simulation_error"``, message in ``info["error"]``).

    **Info**: ``progress, s, lap, on_track, mu_true, t, u_applied`` (and ``end_reason``, ``error``).

    **Render**: ``render_mode="rgb_array"``: :meth:`render` returns a ``(480, 480, 3)`` uint8 frame
    (matplotlib, Agg): the track borders, the path of the last :data:`RENDER_PATH_S` and the car.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, track=None, scenario=None, laps: int = 3, max_time: float = 60.0,
                 params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS, dt: float = 0.02,
                 substeps: int | None = None, v0: float | None = None, off_track_penalty: float = 0.05,
                 init_noise=None, backend: str = "casadi", observation: str = "state",
                 lookahead=DEFAULT_LOOKAHEAD_M, max_off_track_time: float = MAX_OFF_TRACK_TIME_S,
                 max_spin_time: float = MAX_SPIN_TIME_S, render_mode: str | None = None, plant: str = "orca"):
        if not (isinstance(laps, int) and laps >= 1):
            raise LlampcInputError(f"laps must be an integer >= 1, got {laps!r}")
        if not (max_time > 0):
            raise LlampcInputError(f"max_time must be > 0 s, got {max_time!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise LlampcInputError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                                   f"got {render_mode!r}")
        if plant not in PLANT_DEFAULTS:
            raise LlampcInputError(f"plant must be one of {', '.join(PLANT_DEFAULTS)}, got {plant!r}")
        v0 = PLANT_DEFAULTS[plant]["v0"] if v0 is None else v0
        substeps = PLANT_DEFAULTS[plant]["substeps"] if substeps is None else substeps
        self.track = _resolve_track(track)
        self.schedule = _resolve_scenario(scenario, getattr(self.track, "name", ""))
        self.laps, self.max_time, self.v0 = laps, float(max_time), float(v0)
        self.off_track_penalty = float(off_track_penalty)
        self.init_noise = None if init_noise is None else np.broadcast_to(np.asarray(init_noise, float), (NX,)).copy()
        if self.init_noise is not None and np.any(self.init_noise < 0):
            raise LlampcInputError("init_noise must be >= 0 (standard deviations of the 6 states)")
        self.plant = plant
        if plant == "orca":
            self.sim = Simulator(params=params, limits=limits, schedule=self.schedule, track=self.track, dt=dt,
                                 substeps=substeps, backend=backend)
        else:
            from .interface import make_plant

            self.sim = make_plant(plant, schedule=self.schedule, track=self.track, dt=dt, substeps=substeps)
            limits = self.sim.limits
        self.race_end = RaceEnd(self.track, dt, max_off_track_time, max_spin_time)
        self.observation = observation
        self.lookahead = _check_lookahead(lookahead)
        self.observation_space = self._observation_space()
        self.action_space = spaces.Box(limits.lower, limits.upper, dtype=np.float64)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.sim.dt}
        self._x0 = start_state(self.track, self.v0)
        self._path = deque(maxlen=max(1, round(RENDER_PATH_S / self.sim.dt)))
        self._frame = None

    def _observation_space(self) -> spaces.Box:
        if self.observation == "state":
            return spaces.Box(-np.inf, np.inf, shape=(NX,), dtype=np.float64)
        if self.observation != "track":
            raise LlampcInputError(f"observation must be one of {', '.join(OBSERVATIONS)}, got {self.observation!r}")
        if not hasattr(self.track, "curvature"):
            raise LlampcInputError("observation='track' needs a track with curvature(s) (a llampc.tracks.Track)")
        k = len(self.lookahead)
        low = np.concatenate([[0.0, -np.inf, -np.pi], np.full(k + 3, -np.inf)])
        high = np.concatenate([[float(self.track.length), np.inf, np.pi], np.full(k + 3, np.inf)])
        return spaces.Box(low, high, dtype=np.float64)

    def _obs(self, x: np.ndarray) -> np.ndarray:
        """The observation of state ``x`` (a new array)."""
        if self.observation == "state":
            return np.array(x, dtype=float)
        s, n = self.track.project(x[:2], s_hint=self._s_obs)
        s, n = float(s), float(n)
        self._s_obs = s
        heading = float(self.track.interpolate(np.array(s))[1])
        epsi = math.remainder(float(x[2]) - heading, 2 * math.pi)
        kappa = np.asarray(self.track.curvature(s + self.lookahead), dtype=float)
        return np.concatenate([[s, n, epsi], kappa, x[3:6]])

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
        x = self.sim.reset(x0)
        self.race_end.reset(self.sim.t, self.sim.s)
        self._done, self._s_obs = False, None
        self._path.clear()
        self._path.append(x[:2])
        return self._obs(x), self._info()

    def step(self, action):
        if getattr(self, "_done", None) is None:
            raise RuntimeError("call reset() before step()")
        try:
            r = self.sim.step(np.asarray(action, float))
        except SimulationError as e:
            info = self._info(on_track=False)
            info["error"], info["end_reason"] = str(e), "simulation_error"
            self._done = True
            return self._obs(self.sim.x), -self.off_track_penalty, False, True, info
        self._path.append(r.x[:2])
        reward = r.progress - (0.0 if r.on_track else self.off_track_penalty)
        info = self._info(r.progress, r.on_track, r.u_applied)
        info["mu_true"] = r.mu_true  # grip over the step just taken
        reason = "laps_completed" if r.lap >= self.laps else self.race_end.update(r.t, r.s, r.x[2], r.on_track)
        if reason is None and r.t >= self.max_time - 1e-9:
            reason = "time_limit"
        terminated = reason in ("laps_completed", "off_track", "spun")
        truncated = reason in ("stuck", "time_limit")
        if reason is not None:
            info["end_reason"] = reason
            self._done = True
        return self._obs(r.x), float(reward), terminated, truncated, info

    def render(self):
        """The current frame, ``(H, W, 3)`` uint8, for ``render_mode="rgb_array"``; else ``None``."""
        if self.render_mode != "rgb_array":
            return None
        if getattr(self, "_done", None) is None:
            raise RuntimeError("call reset() before render()")
        if self._frame is None:
            self._frame = _Frame(self.track)
        return self._frame.draw(self.sim.x, np.asarray(self._path))

    def close(self):
        self._frame = None


class _Frame:
    """A matplotlib figure (Agg canvas, no window) of the track; :meth:`draw` adds the car."""

    def __init__(self, track, size_px: int = RENDER_SIZE_PX):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.fig = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.canvas = FigureCanvasAgg(self.fig)
        ax = self.fig.add_axes((0.02, 0.02, 0.96, 0.96))
        ax.set_aspect("equal")
        ax.axis("off")
        if hasattr(track, "border_polylines"):
            left, right = track.border_polylines()
        else:  # a duck-typed track: the borders from the normals, as Track.border_polylines
            nrm = np.asarray(track.normal(track.s))
            left = track.centre + np.asarray(track.w_left)[:, None] * nrm
            right = track.centre - np.asarray(track.w_right)[:, None] * nrm
        for b in (left, right):
            ax.plot(*np.vstack([b, b[:1]]).T, color="0.15", lw=1.2)
        c = np.vstack([track.centre, track.centre[:1]])
        ax.plot(c[:, 0], c[:, 1], color="0.7", lw=0.8, ls="--")
        self.arrow = 0.04 * float(np.ptp(np.vstack([left, right]), axis=0).max())
        (self.path,) = ax.plot([], [], color="tab:blue", lw=1.5)
        (self.heading,) = ax.plot([], [], color="tab:red", lw=2.5)
        (self.car,) = ax.plot([], [], "o", color="tab:red", ms=7)

    def draw(self, x: np.ndarray, path: np.ndarray) -> np.ndarray:
        self.path.set_data(path[:, 0], path[:, 1])
        self.car.set_data([x[0]], [x[1]])
        tip = x[:2] + self.arrow * np.array([math.cos(x[2]), math.sin(x[2])])
        self.heading.set_data([x[0], tip[0]], [x[1], tip[1]])
        self.canvas.draw()
        return np.ascontiguousarray(np.asarray(self.canvas.buffer_rgba())[..., :3])


def register_env() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="llampc.simulation.env:RacingEnv")
