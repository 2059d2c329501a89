"""The closed-loop race: plant + controller on a track under a friction scenario, with the paper's
metrics and the outputs ``summary.json``, ``trace.csv`` and plots.

``RaceSettings`` is the whole configuration of one race (also a TOML file: top-level keys are
the fields below; tables ``[mpc]``, ``[planner]``, ``[bank]``, ``[lookback]``, ``[scenario]``, ``[apacrace]``,
``[estimator]``).
"""

from __future__ import annotations

import dataclasses
import math
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ConfigError
from ..planning.reference import PlannerSettings
from ..progress import progress as progress_reporter
from ..settings import (
    from_mapping,
    in_range,
    non_negative,
    one_of,
    setting,
    to_dict,
    validate,
)
from .metrics import summarize
from .outputs import write_csv, write_json

CONTROLLERS = ("lla", "oracle", "nominal", "apacrace")


def _check_noise(v):
    if v is None:
        return None
    if len(v) != 6 or any(not math.isfinite(x) or x < 0 for x in v):
        return "must be 6 finite standard deviations >= 0 for [x, y, psi, vx, vy, omega]"
    return None


LAP_LIMIT_SPEED = 1.0
"""Speed [m/s] of the time limit per lap on long tracks (see :meth:`RaceSettings.time_limit_on`)."""


@dataclass(frozen=True)
class RaceSettings:
    """One race."""

    track: str = setting("", "built-in track name or CSV path ('' = the default built-in track)")
    controller: str = setting("lla", "controller: lla | oracle | nominal | apacrace", check=one_of(*CONTROLLERS))
    scenario: str = setting("sudden", "friction scenario name (see `llampc race --list-scenarios`)")
    laps: int = setting(3, "laps to drive", check=in_range(1, 100))
    bank_size: int = setting(20000, "number of models N in the LLA bank", check=in_range(1, 10_000_000))
    window: int = setting(10, "look-back window W [steps]", check=in_range(1, 100_000))
    horizon: int = setting(20, "MPC horizon H [steps]", check=in_range(1, 500))
    seed: int = setting(0, "seed of every random choice (bank sampling, noise)", check=non_negative)
    dt: float = setting(0.02, "control period Ts [s]", check=in_range(1e-4, 1.0))
    speed_scale: float = setting(PlannerSettings.speed_scale, "factor on the planned speed profile (the paper uses "
                                 "0.9 on a less conservative profile; a [planner] table's speed_scale overrides it)",
                                 check=in_range(0.0, 2.0, lo_open=True))
    gamma: float = setting(0.6, "exponential smoothing of the friction estimate (0 < gamma <= 1); 0.6 with "
                                "the mean of mu_top_k models (the estimator's own default, 0.3, is for the "
                                "paper's single model: see benchmarks/README.md)",
                           check=in_range(0.0, 1.0, lo_open=True))
    max_time: float = setting(0.0, "time limit [s] (0 = 20 s per lap, or on a long track the time to drive its "
                                   "laps at 1 m/s)", check=non_negative)
    state_noise: list[float] | None = setting(None, "std. dev. of Gaussian noise on the observed "
                                              "[x, y, psi, vx, vy, omega] (not on the plant)", check=_check_noise)
    bank_backend: str = setting("auto", "bank kernel backend: auto | c | numpy32 | numpy64", check=one_of("auto", "c", "numpy32", "numpy64"))
    mpc_solver: str = setting("rti", "NMPC solver: rti | sqp | ipopt")
    plant_substeps: int = setting(10, "RK4 sub-steps of the plant per period", check=in_range(1, 1000))
    mu_top_k: int = setting(100, "lla: friction estimate from the mean mu of the K best models of the window "
                                 "(1 = the selected model only, as in the paper; at most bank_size are used; "
                                 "a smaller mu error, see benchmarks/README.md)", check=in_range(1, 10_000_000))
    model_top_k: int = setting(100, "lla: the MPC's model parameters: the mean theta of the K best models of the "
                                    "window (1 = the selected model, as in the paper; at most bank_size are used; "
                                    "at the limit the mean keeps the car on track, see benchmarks/README.md)",
                               check=in_range(1, 10_000_000))

    plant: str = setting("orca", "the plant: orca (the 1:43 car) | commonroad-mb (the CommonRoad multibody model of a "
                                 "full-size car, optional extra highfidelity; the controller uses the fullsize "
                                 "vehicle preset)", check=one_of("orca", "commonroad-mb"))

    max_off_track_time: float = setting(5.0, "end the race ('off_track') when the car has been off the track for "
                                             "longer than this without a break [s] (0 = never)", check=non_negative)
    max_spin_time: float = setting(1.0, "end the race ('spun') when the car has been facing more than 90 deg away "
                                        "from the track direction for longer than this [s] (0 = never)",
                                   check=non_negative)

    def __post_init__(self):
        validate(self)
        if self.controller == "lla":
            steps = self.run_steps
            if self.window > steps:
                raise ConfigError(f"RaceSettings.window = {self.window}: must be <= the run length "
                                  f"max_time / dt = {steps} steps (otherwise no model is ever selected)")

    @property
    def time_limit(self) -> float:
        """The time limit of the race [s] on a track of at most ``20 m x LAP_LIMIT_SPEED``: ``max_time``, or
        20 s per lap when it is 0 (:meth:`time_limit_on` for a given track)."""
        return self.max_time or 20.0 * self.laps

    def time_limit_on(self, track_length: float) -> float:
        """The time limit [s] on a track of ``track_length`` [m]: ``max_time``, or per lap 20 s or the time
        to drive the lap at :data:`LAP_LIMIT_SPEED`, whichever is longer (a full-size circuit's laps
        take minutes)."""
        return self.max_time or self.laps * max(20.0, float(track_length) / LAP_LIMIT_SPEED)

    @property
    def run_steps(self) -> int:
        """The most control steps the race can take: ``ceil(time_limit / dt)``."""
        return int(math.ceil(self.time_limit / self.dt - 1e-9))

    def run_steps_on(self, track_length: float) -> int:
        """The most control steps on a track of ``track_length`` [m]: ``ceil(time_limit_on / dt)``."""
        return int(math.ceil(self.time_limit_on(track_length) / self.dt - 1e-9))


# -- resources and tables, checked before anything is built --------------------------------------
def bank_memory_bytes(bank_size: int, window: int, backend: str = "auto") -> int:
    """Estimated peak memory [bytes] of an LLA bank of ``bank_size`` models with window ``window``.

    Per model: ``theta`` (8 float64) twice (sampling draws and the bank), the kernel's copy of it,
    ``mu`` and structure, the look-back ring (``window`` values of the kernel dtype), its float64
    running sum and exclusion counts, and kernel scratch rows; rounded up (an estimate, not a bound).
    """
    item = 8 if backend == "numpy64" else 4
    per_model = 2 * 64 + 8 * item + 8 + 8 + window * item + 8 + 4 + 4 * item
    return int(bank_size) * int(per_model)


def available_memory_bytes() -> int | None:
    """Memory the process may still use [bytes]: ``MemAvailable`` of ``/proc/meminfo`` (Linux), else the
    free physical pages, else ``None`` (unknown: no check)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import os

        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


MEMORY_FRACTION = 0.8
"""A bank may take at most this fraction of the available memory."""


def check_memory(settings: "RaceSettings", available: int | None = None) -> None:
    """Refuse (:class:`ConfigError`) an LLA bank that would not fit in memory (see :func:`bank_memory_bytes`)."""
    if settings.controller != "lla":
        return
    need = bank_memory_bytes(settings.bank_size, settings.window, settings.bank_backend)
    avail = available_memory_bytes() if available is None else available
    if avail is not None and need > MEMORY_FRACTION * avail:
        raise ConfigError(f"bank_size = {settings.bank_size} with window = {settings.window} needs about "
                          f"{need / 2**30:.3g} GiB, more than {MEMORY_FRACTION:.0%} of the "
                          f"{avail / 2**30:.3g} GiB of memory available; use a smaller bank or window")


TABLES = ("mpc", "planner", "bank", "lookback", "refine", "scenario", "apacrace", "estimator", "oracle")
"""Tables a race configuration may have."""

_TOP_LEVEL_IN_TABLE = {"lookback": {"window": "window", "dt": "dt", "backend": "bank_backend"}}
"""Settings of a table's class that a race sets at its top level instead: key -> top-level key."""


def _table_settings() -> dict[str, type]:
    """The settings class of every table but ``[scenario]`` (a schedule: ``scenario_from_config``)."""
    from ..adaptation import BankBounds, LookBackSettings
    from ..adaptation.refine import RefineSettings
    from ..control.apacrace import APACRaceSettings
    from ..control.controllers import OracleSettings
    from ..control.estimation import EstimatorSettings
    from ..control.mpc import MPCSettings
    from ..planning.reference import PlannerSettings

    return {"mpc": MPCSettings, "planner": PlannerSettings, "bank": BankBounds, "lookback": LookBackSettings,
            "refine": RefineSettings, "apacrace": APACRaceSettings, "estimator": EstimatorSettings,
            "oracle": OracleSettings}


def validate_tables(tables: dict, where: str = "") -> None:
    """Check every table of a race configuration strictly, whatever the controller (a key of a table
    the chosen controller does not use is still checked). Raises :class:`ConfigError`."""
    from ..settings import suggest
    from ..simulation import scenario_from_config

    pre = f"{where}: " if where else ""
    settings_of = _table_settings()
    for name, table in tables.items():
        if name not in TABLES:
            shown = name if name.isprintable() else repr(name)
            raise ConfigError(f"{pre}unknown table [{shown}]{suggest(name, TABLES)}; known: {', '.join(sorted(TABLES))}")
        if not isinstance(table, dict):
            raise ConfigError(f"{pre}[{name}] must be a table, got {type(table).__name__}")
        label = f"{pre}[{name}]"
        top_level = _TOP_LEVEL_IN_TABLE.get(name, {})
        for key, top in top_level.items():
            if key in table:
                raise ConfigError(f"{label}: {key!r} is not a key of this table: set the top-level {top!r} instead")
        if name == "scenario":
            scenario_from_config(table, where=label)
        else:
            from_mapping(settings_of[name], table, where=label, exclude=top_level)


def check_setup(settings: "RaceSettings", tables: dict, track) -> None:
    """Cross-checks of the settings, the tables and the track (:class:`ConfigError`): the ``[mpc]``
    horizon and period must be the race's (they also size the planner and the bank's prediction),
    and the car with its margin must fit inside the narrowest point of the track."""
    mpc = tables.get("mpc", {})
    for key, top, value in (("horizon", "horizon", settings.horizon), ("Ts", "dt", settings.dt)):
        if key in mpc and not math.isclose(float(mpc[key]), float(value), rel_tol=1e-12):
            raise ConfigError(f"[mpc].{key} = {mpc[key]!r} differs from the race's {top} = {value!r}: "
                              f"set the top-level {top!r} instead (it sizes the planner and the look-back too)")
    planner = dict(tables.get("planner", {}))
    planner.setdefault("speed_scale", settings.speed_scale)
    ps = from_mapping(PlannerSettings, planner, where="[planner]")
    shrink = ps.half_width + ps.boundary_margin
    narrowest = float(np.min(np.asarray(track.w_left) + np.asarray(track.w_right)))
    if 2 * shrink > narrowest:
        raise ConfigError(f"[planner]: half_width + boundary_margin = {shrink:.4g} m leaves no corridor on track "
                          f"{track.name!r} (its narrowest point is {narrowest:.4g} m wide)")


def load_config(path) -> tuple[RaceSettings, dict[str, Any]]:
    """Read a TOML race configuration: ``(RaceSettings, tables)`` (tables for mpc/planner/... ).

    Unknown keys and bad values raise :class:`ConfigError` naming the file.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))  # TOML's own newlines: a bare CR is an error
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML config file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    settings = from_mapping(RaceSettings, top, where=str(path))
    validate_tables(tables, where=str(path))
    return settings, tables


class RaceInterrupted(KeyboardInterrupt):
    """A race stopped by Ctrl-C; ``result`` holds what was driven (``summary['partial']`` is true,
    ``end_reason`` ``"interrupted"``)."""

    def __init__(self, result: "RaceResult"):
        super().__init__("race interrupted")
        self.result = result


class RaceFailed(RuntimeError):
    """A race stopped by an exception of the controller or the runner (the cause is chained);
    ``result`` holds the partial race (``summary['partial']`` true, ``end_reason`` ``"error: ..."``)."""

    def __init__(self, message: str, result: "RaceResult"):
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class RaceSummary:
    """The identity and the paper's metrics of one race; :meth:`to_dict` is ``summary.json``.

    Times in seconds, distances in metres; ``None`` where a metric is undefined (no lap, no step).
    The metrics cover the race until the target lap count (see :func:`.metrics.summarize`).
    """

    track: str
    """Name of the track raced."""
    controller: str
    """Controller: ``lla``, ``oracle``, ``nominal`` or ``apacrace``."""
    scenario: str
    """Friction scenario: its name, or the ``kind`` of a ``[scenario]`` table."""
    seed: int
    """Seed of every random choice (bank sampling, noise)."""
    bank_size: int | None
    """Models N in the LLA bank (``None`` for the other controllers)."""
    window: int | None
    """Look-back window W [steps] (``None`` for the other controllers)."""
    horizon: int
    """MPC horizon H [steps]."""
    laps_target: int
    """Laps the race was to drive."""
    laps_completed: int
    """Laps driven (at most ``laps_target``)."""
    lap_times_s: list[float]
    """Duration of each completed lap, the first from the standing start [s]."""
    race_time_s: float | None
    """Sum of ``lap_times_s`` [s] (``None`` without a completed lap)."""
    violation_time_s: float
    """Time with the car off the track [s]."""
    mean_deviation_m: float | None
    """Mean absolute lateral distance to the race line [m]."""
    max_deviation_m: float | None
    """Largest absolute lateral distance to the race line [m]."""
    step_time_ms: dict[str, float | None]
    """Controller time per period [ms]: ``median``, ``p99``, ``max``, ``mean`` (step + preparation)."""
    mpc_cost_mean: float | None
    """Mean NMPC cost over the steps with a finite cost."""
    mu_abs_error_mean: float | None
    """Mean ``|mu_est - mu_true|`` over the steps where both are finite."""
    solver_failures: int
    """Steps whose NMPC solve failed."""
    rejected_samples: int
    """Steps whose observation the look-back rejected (non-finite)."""
    end_reason: str
    """Why the race ended: ``laps_completed``, ``time_limit``, ``stuck``, ``off_track``, ``spun``,
    ``simulation_error: ...``, ``interrupted`` or ``error: ...``."""
    partial: bool
    """Whether the race was cut short by Ctrl-C or an exception (the trace is what was driven)."""
    fallbacks: dict[str, int]
    """Steps the NMPC fell back to its ``shifted`` previous plan or to ``brake``."""
    substituted_observations: int
    """Steps with non-finite observed components replaced by the last plan's prediction."""
    sim_time_s: float
    """Simulated time at the last recorded step [s]."""
    wall_time_s: float
    """Wall time of the closed loop [s] (without setup and planning)."""
    controller_info: dict
    """What the controller reports about itself (e.g. the bank kernel backend)."""
    settings: dict
    """The :class:`RaceSettings` of the race, ``track`` resolved (so they rerun the same race)."""
    llampc_version: str
    """Version of llampc that raced."""
    mu_std_mean: float | None = None
    """Mean spread of the friction estimate (trace column ``mu_std``) where it is finite; ``None``
    without that column."""

    def to_dict(self) -> dict:
        """The fields in order, as ``summary.json`` holds them (nested values copied)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, summary: dict) -> "RaceSummary":
        """The fields of a ``summary.json`` mapping (keys it adds, e.g. ``plots``, are left out)."""
        missing = [f.name for f in dataclasses.fields(cls)
                   if f.name not in summary and f.default is dataclasses.MISSING]
        if missing:
            raise ConfigError(f"race summary: missing {', '.join(missing)}")
        return cls(**{f.name: summary[f.name] for f in dataclasses.fields(cls) if f.name in summary})


@dataclass
class RaceResult:
    """The outcome of a race: ``summary`` (dict, as in summary.json: :meth:`RaceSummary.to_dict`),
    ``trace`` (an array per name of :data:`TRACE_COLUMNS`), the track and race line raced."""

    summary: dict
    trace: dict
    track: Any = None
    raceline: Any = None

    @property
    def outcome(self) -> RaceSummary:
        """``summary`` as a typed :class:`RaceSummary`."""
        return RaceSummary.from_dict(self.summary)


_TRACE_SOURCES = {  # trace column -> its value from (plant step result r, diagnostics d, step time [s])
    "t": lambda r, d, st: r.t, "x": lambda r, d, st: r.x[0], "y": lambda r, d, st: r.x[1],
    "psi": lambda r, d, st: r.x[2], "vx": lambda r, d, st: r.x[3], "vy": lambda r, d, st: r.x[4],
    "omega": lambda r, d, st: r.x[5], "d": lambda r, d, st: r.u_applied[0],
    "delta": lambda r, d, st: r.u_applied[1], "mu_true": lambda r, d, st: r.mu_true,
    "mu_est": lambda r, d, st: d.mu_est, "model_index": lambda r, d, st: d.model_index,
    "on_track": lambda r, d, st: r.on_track, "step_time_ms": lambda r, d, st: st * 1e3,
    "s": lambda r, d, st: r.s, "lap": lambda r, d, st: r.lap, "v_ref": lambda r, d, st: d.v_ref,
    "deviation": lambda r, d, st: d.deviation, "mpc_cost": lambda r, d, st: d.mpc_cost,
    "mpc_success": lambda r, d, st: d.mpc_success, "fallback": lambda r, d, st: d.fallback,
    "sample_rejected": lambda r, d, st: d.sample_rejected,
    "obs_substituted": lambda r, d, st: getattr(d, "obs_substituted", False),
}
TRACE_COLUMNS = tuple(_TRACE_SOURCES)
"""Columns of a race trace (``trace.csv``): one row per control step, after the plant's step."""

SPREAD_COLUMN = "mu_std"
"""The extra trace column of a controller that reports the spread of its friction estimate
(``reports_spread``: LLA-MPC with bank refinement or a ``[planner] mu_quantile``)."""


class TraceRecorder:
    """The trace of a race: a row per step, a value per name of :data:`TRACE_COLUMNS` (and
    :data:`SPREAD_COLUMN` with ``spread``)."""

    def __init__(self, spread: bool = False):
        sources = dict(_TRACE_SOURCES)
        if spread:
            sources[SPREAD_COLUMN] = lambda r, d, st: d.mu_std
        self.columns = tuple(sources)
        """The names of the columns."""
        self._columns = [(list(), source) for source in sources.values()]

    def record(self, res, diag, step_time_s: float) -> None:
        """Append the row of a step: the plant's result ``res``, the controller's diagnostics
        ``diag`` and its compute time ``step_time_s`` [s]."""
        for values, source in self._columns:
            values.append(source(res, diag, step_time_s))

    def last(self) -> dict:
        """The last complete row (``{}`` before the first)."""
        n = min(len(values) for values, _ in self._columns)
        return {k: c[0][n - 1] for k, c in zip(self.columns, self._columns, strict=True)} if n else {}

    def arrays(self) -> dict[str, np.ndarray]:
        """The trace as column arrays (complete rows only: an interrupt may stop a row half-way)."""
        n = min(len(values) for values, _ in self._columns)
        return {k: np.asarray(c[0][:n]) for k, c in zip(self.columns, self._columns, strict=True)}


STUCK_TIME_S = 3.0
"""A race ends ``"stuck"`` when the car has not made ``STUCK_PROGRESS_M`` of progress for this long [s]."""
STUCK_PROGRESS_M = 0.05


class RaceEnd:
    """Whether a race ends after a step, and why: the laps are done, or the car is stuck, off the
    track or facing backwards for too long (``RaceSettings.max_off_track_time``, ``max_spin_time``)."""

    def __init__(self, settings: RaceSettings, track):
        self.settings, self.track = settings, track
        self._progress_t = self._progress_s = 0.0
        self._off_since = self._spin_since = None

    def check(self, res) -> str | None:
        """The end reason after the plant's step ``res`` (``StepResult``), or ``None`` to go on."""
        st = self.settings
        if res.lap >= st.laps:
            return "laps_completed"
        if res.s > self._progress_s + STUCK_PROGRESS_M:
            self._progress_t, self._progress_s = res.t, res.s
        elif res.t - self._progress_t > STUCK_TIME_S:
            return "stuck"
        self._off_since = self._since(self._off_since, not res.on_track, res.t)
        if self._too_long(self._off_since, res.t, st.max_off_track_time):
            return "off_track"
        heading = float(self.track.interpolate(np.array(res.s))[1])
        backwards = abs(math.remainder(float(res.x[2]) - heading, 2 * math.pi)) > math.pi / 2
        self._spin_since = self._since(self._spin_since, backwards, res.t)
        if self._too_long(self._spin_since, res.t, st.max_spin_time):
            return "spun"
        return None

    def _since(self, since, condition: bool, t: float):
        """Start time of a condition that holds at the end of the step ending at ``t`` (or ``None``)."""
        return None if not condition else (t - self.settings.dt if since is None else since)

    @staticmethod
    def _too_long(since, t: float, limit: float) -> bool:
        return limit > 0 and since is not None and t - since > limit + 1e-9


def build_summary(settings: RaceSettings, track, scenario: str, trace: dict, *, end_reason: str,
                  partial: bool, wall_time_s: float, controller_info: dict) -> RaceSummary:
    """The :class:`RaceSummary` of a race from its settings, track, scenario name and trace."""
    import warnings

    lla = settings.controller == "lla"
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        metrics = summarize(trace, track.length, settings.dt, settings.laps)
    fallback = trace["fallback"].astype(str) if len(trace["t"]) else np.zeros(0, str)
    return RaceSummary(
        track=track.name, controller=settings.controller, scenario=scenario, seed=settings.seed,
        bank_size=settings.bank_size if lla else None, window=settings.window if lla else None,
        horizon=settings.horizon, laps_target=settings.laps, **metrics,
        end_reason=end_reason, partial=partial,
        fallbacks={f: int(np.sum(fallback == f)) for f in ("shifted", "brake")},
        substituted_observations=int(np.sum(np.asarray(trace["obs_substituted"], bool))),
        sim_time_s=float(trace["t"][-1]) if len(trace["t"]) else 0.0, wall_time_s=wall_time_s,
        controller_info=controller_info, settings=dict(to_dict(settings), track=settings.track or track.name),
        llampc_version=__version__, mu_std_mean=_finite_mean(trace.get(SPREAD_COLUMN)))


def _finite_mean(values) -> float | None:
    """Mean of the finite values (``None`` for none or no column)."""
    if values is None:
        return None
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None


@dataclass
class _Race:
    """What a race needs, built before its first step."""

    track: Any
    raceline: Any
    controller: Any
    sim: Any
    scenario: str
    x0: np.ndarray
    estimator: Any = None
    """The state estimator between the observation and the controller (None: off)."""


def _build_race(settings: RaceSettings, tables: dict, track, progress: bool = False) -> _Race:
    """Check the settings, then load the track and plan it, and build the controller, the state
    estimator (``[estimator]``, :func:`~llampc.control.estimation.build_estimator`) and the plant."""
    from ..control import estimation
    from ..control.factory import build_controller, planner_settings
    from ..simulation import (
        scenario_from_config,
        scenario_from_name,
        start_state,
    )
    from ..simulation.interface import make_plant, plant_vehicle
    from ..tracks import DEFAULT_TRACK, load_track

    validate_tables(tables)
    check_memory(settings)
    vehicle = plant_vehicle(settings.plant)
    if vehicle.name != "orca":
        from ..simulation.commonroad import vehicle_parameters
        from .highfidelity import vehicle_tables

        vehicle_parameters(vehicle.commonroad_vehicle)  # the optional extra is there, before planning
        tables = vehicle_tables(tables, vehicle, settings.speed_scale)
    track = track if track is not None else load_track(settings.track or DEFAULT_TRACK)
    check_setup(settings, tables, track)
    if "scenario" in tables:
        schedule = scenario_from_config(tables["scenario"])
        scenario = getattr(schedule, "name", None) or tables["scenario"].get("kind", "custom")
    else:
        schedule = scenario_from_name(settings.scenario, track.name)
        scenario = settings.scenario
    estimator = estimation.build_estimator(from_mapping(estimation.EstimatorSettings, tables.get("estimator", {}),
                                                        where="[estimator]"), settings.state_noise, settings.dt)
    if estimator is not None:  # noisy races only
        tables = estimation.noisy_mpc_tables(tables, estimator.settings, settings.controller)
        tables = estimation.noisy_planner_tables(tables, estimator.settings)
    psettings = planner_settings(settings, tables)
    raceline, library = _plan(settings, tables, track, vehicle, progress)
    controller = build_controller(settings, tables, track, raceline, library, vehicle=vehicle)
    sim = make_plant(settings.plant, schedule=schedule, track=track, dt=settings.dt, substeps=settings.plant_substeps)
    if settings.plant == "orca":
        # a min-time lap's path may start near a border: the car starts on it (the paper's mode: on the centre)
        x0 = start_state(track, path=raceline if psettings.reference == "min-time" else None)
    else:
        x0 = start_state(track, v0=START_SPEED_FULLSIZE)
    sim.reset(x0)
    controller.reset(x0)
    if estimator is not None:
        controller.info = dict(getattr(controller, "info", {}), estimator=estimator.settings.model)
        estimation.for_noisy_race(controller, estimator.settings)  # noisy races only: noise-free ones are unchanged
    return _Race(track, raceline, controller, sim, scenario, x0, estimator)


START_SPEED_FULLSIZE = 5.0
"""Start speed of the full-size car [m/s] (a rolling start: the multibody tyres are singular at rest)."""


def _plan(settings: RaceSettings, tables: dict, track, vehicle, progress: bool):
    """The reference of the race: the planner's, for the vehicle preset's car."""
    from ..control.factory import planner_settings
    from ..planning.mintime import plan_reference

    if vehicle.name == "orca":
        return plan_reference(track, planner_settings(settings, tables), progress=progress)
    from .highfidelity import plan_fullsize

    return plan_fullsize(track, vehicle, planner_settings(settings, tables), progress=progress)


class _RaceProgress:
    """Feeds a progress reporter the race's completion in steps of 0.5 %: the larger of the distance
    fraction (of ``laps`` laps) and the time fraction (of the time limit). Per step only a few
    float operations; the reporter is called at each further 0.5 % (see benchmarks/README.md)."""

    SCALE = 200

    def __init__(self, reporter, settings: RaceSettings, length: float):
        self._update, self._shown, self._next = reporter.update, 0, 1.0
        self._per_m = self.SCALE / (settings.laps * length)
        self._per_s = self.SCALE / settings.time_limit_on(length)

    def __call__(self, res) -> None:
        by_s, by_t = res.s * self._per_m, res.t * self._per_s
        if by_s >= self._next or by_t >= self._next:
            self._advance(by_s if by_s > by_t else by_t)

    def _advance(self, done: float) -> None:
        n = min(int(done), self.SCALE)
        self._update(n - self._shown)
        self._shown, self._next = n, (n + 1.0 if n < self.SCALE else math.inf)


def _race_status(recorder: TraceRecorder, laps: int) -> str:
    """The progress line's status: lap, time, speed and friction of the last step."""
    r = recorder.last()
    if not r:
        return f"lap 1/{laps}"
    return (f"lap {min(r['lap'] + 1, laps)}/{laps}, t {r['t']:.2f} s, v {r['vx']:.2f} m/s, "
            f"mu est {r['mu_est']:.3f} true {r['mu_true']:.3f}")


def _start(estimator, x_obs):
    """Start the estimator at the first observation (finite components; the rest from zero)."""
    estimator.reset(np.where(np.isfinite(x_obs), x_obs, 0.0))
    return x_obs


def _drive(settings: RaceSettings, race: _Race, recorder: TraceRecorder, tick, observe) -> str:
    """Step the closed loop until the race ends (recording each step); returns the end reason."""
    from ..control.controllers import Observation, Truth
    from ..simulation import SimulationError

    controller, sim = race.controller, race.sim
    rng = np.random.default_rng([settings.seed, 7])
    noise = None if settings.state_noise is None else np.asarray(settings.state_noise, float)
    end = RaceEnd(settings, race.track)
    x, u_prev = race.x0.copy(), np.zeros(2)
    truth = Truth(sim.true_theta(), sim.true_mu(), sim.params) if controller.needs_truth else None
    for k in range(settings.run_steps_on(race.track.length)):
        x_obs = x if noise is None else x + noise * rng.standard_normal(6)
        if observe is not None:
            x_obs = np.asarray(observe(k, np.array(x_obs, float)), float)
        t0 = time.perf_counter()
        if race.estimator is not None:  # the car's state estimator (controller side, timed with it)
            x_obs = (race.estimator.update(x_obs, u_prev, getattr(controller, "model_theta", None)) if k
                     else _start(race.estimator, x_obs))
        obs = Observation(t=sim.t, x=x_obs, u_prev=u_prev, truth=truth)
        u = controller.step(obs)
        controller.prepare_next()  # the preparation phase (a real car: while waiting for the next state)
        step_time = time.perf_counter() - t0  # the controller's whole work per period
        diag = controller.diagnostics
        try:
            res = sim.step(u)
        except SimulationError as e:
            return f"simulation_error: {e}"
        x, u_prev = res.x, res.u_applied
        if controller.needs_truth:  # only the Oracle may read the plant's truth
            truth = Truth(sim.true_theta(), sim.true_mu(), sim.params)
        recorder.record(res, diag, step_time)
        tick(res)
        reason = end.check(res)
        if reason is not None:
            return reason
    return "time_limit"


def run_race(settings: RaceSettings = RaceSettings(), tables: dict | None = None, *,
             progress: bool = False, track=None, observe=None) -> RaceResult:
    """Race ``settings.controller`` for ``settings.laps`` laps and return the metrics and trace.

    The race ends (``summary['end_reason']``) when the laps are done (``"laps_completed"``), at the
    time limit (``"time_limit"``), when the car is stuck (no progress for 3 s: ``"stuck"``), off the
    track for longer than ``max_off_track_time`` (``"off_track"``), facing backwards for longer than
    ``max_spin_time`` (``"spun"``), or on a simulation error (``"simulation_error: ..."``).

    Faults and their safe behaviour (counted in the summary):

    * solver failure or timeout: the NMPC falls back to its shifted previous plan, then brakes
      (``solver_failures``, ``fallbacks``);
    * a non-finite observed state: the look-back rejects the sample and holds its model
      (``rejected_samples``), the NMPC and planner get the last plan's prediction for the
      non-finite components (``substituted_observations``);
    * Ctrl-C: raises :class:`RaceInterrupted`, an exception of the controller: :class:`RaceFailed`,
      both carrying the partial result (``summary['partial'] = True``).

    ``progress``: report the race's progress on stderr (:func:`llampc.progress.progress`).
    ``observe(k, x_obs) -> x_obs`` (optional, for fault injection) may change the state the
    controller observes at step ``k`` (after the noise of ``settings.state_noise``, before the state
    estimator of the ``[estimator]`` table, which runs by default when there is noise).
    """
    tables = dict(tables or {})
    race = _build_race(settings, tables, track, progress)
    recorder = TraceRecorder(spread=bool(getattr(race.controller, "reports_spread", False)))
    end_reason, abort = "time_limit", None
    t_wall = time.perf_counter()
    with progress_reporter(_RaceProgress.SCALE, f"race {race.track.name} {settings.controller}",
                           status=lambda: _race_status(recorder, settings.laps), enabled=progress) as bar:
        try:
            end_reason = _drive(settings, race, recorder, _RaceProgress(bar, settings, race.track.length), observe)
        except KeyboardInterrupt as e:
            abort, end_reason = e, "interrupted"
        except Exception as e:  # noqa: BLE001 - kept as a partial result, re-raised as RaceFailed
            abort, end_reason = e, f"error: {type(e).__name__}: {e}"
    trace = recorder.arrays()
    summary = build_summary(settings, race.track, race.scenario, trace, end_reason=end_reason,
                            partial=abort is not None, wall_time_s=time.perf_counter() - t_wall,
                            controller_info=getattr(race.controller, "info", {}))
    result = RaceResult(summary.to_dict(), trace, race.track, race.raceline)
    if isinstance(abort, KeyboardInterrupt):
        raise RaceInterrupted(result) from abort
    if abort is not None:
        raise RaceFailed(f"the race stopped at t = {summary.sim_time_s:.2f} s: {end_reason}", result) from abort
    return result


def write_outputs(result: RaceResult, out_dir, plots: bool = True) -> Path:
    """Write ``trace.csv``, the plots (optionally) and ``summary.json`` as the run folder ``out_dir``.

    The files go into a new sibling folder that replaces ``out_dir`` as a whole once they are all
    written (:func:`~llampc.experiments.outputs.replacing_folder`): the folder holds this run's
    outputs only, and an error or Ctrl-C while writing leaves the previous run's folder as it was.
    A folder holding other files than a run's is refused (:class:`LlampcInputError`), not replaced.
    """
    from .outputs import replacing_folder

    out = Path(out_dir)
    with replacing_folder(out) as tmp:
        write_csv(tmp / "trace.csv", result.trace)
        if plots and len(result.trace["t"]):
            from .plots import race_plots
            result.summary["plots"] = [p.name for p in race_plots(result, tmp)]
        write_json(tmp / "summary.json", result.summary)
    return out
