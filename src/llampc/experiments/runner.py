"""The closed-loop race: plant + controller on a track under a friction scenario, with the paper's
metrics and the outputs ``summary.json``, ``trace.csv`` and plots.

``RaceSettings`` is the whole configuration of one race (also a TOML file: top-level keys are
the fields below; tables ``[mpc]``, ``[planner]``, ``[bank]``, ``[lookback]``, ``[scenario]``, ``[apacrace]``).
"""

from __future__ import annotations

import math
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ConfigError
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
    speed_scale: float = setting(1.0, "factor on the planned speed profile (the paper uses 0.9 on a less conservative profile)",
                                 check=in_range(0.0, 2.0, lo_open=True))
    gamma: float = setting(0.3, "exponential smoothing of the friction estimate (0 < gamma <= 1)",
                           check=in_range(0.0, 1.0, lo_open=True))
    max_time: float = setting(0.0, "time limit [s] (0 = 20 s per lap)", check=non_negative)
    state_noise: list[float] | None = setting(None, "std. dev. of Gaussian noise on the observed "
                                              "[x, y, psi, vx, vy, omega] (not on the plant)", check=_check_noise)
    bank_backend: str = setting("auto", "bank kernel backend: auto | c | numpy32 | numpy64", check=one_of("auto", "c", "numpy32", "numpy64"))
    mpc_solver: str = setting("rti", "NMPC solver: rti | sqp | ipopt")
    plant_substeps: int = setting(10, "RK4 sub-steps of the plant per period", check=in_range(1, 1000))
    mu_top_k: int = setting(100, "lla: friction estimate from the mean mu of the K best models of the window "
                                 "(1 = the selected model only, as in the paper; at most bank_size are used). "
                                 "100 halves the mu error without noise and cuts it by ~20 % with realistic "
                                 "noise (benchmarks/noise_study.py)", check=in_range(1, 10_000_000))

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
        """The time limit of the race [s]: ``max_time``, or 20 s per lap when it is 0."""
        return self.max_time or 20.0 * self.laps

    @property
    def run_steps(self) -> int:
        """The most control steps the race can take: ``ceil(time_limit / dt)``."""
        return int(math.ceil(self.time_limit / self.dt - 1e-9))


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


TABLES = ("mpc", "planner", "bank", "lookback", "scenario", "apacrace")
"""Tables a race configuration may have."""

_TOP_LEVEL_IN_TABLE = {"lookback": {"window": "window", "dt": "dt", "backend": "bank_backend"}}
"""Settings of a table's class that a race sets at its top level instead: key -> top-level key."""


def _table_settings() -> dict[str, type]:
    """The settings class of every table but ``[scenario]`` (a schedule: ``scenario_from_config``)."""
    from ..adaptation import BankBounds, LookBackSettings
    from ..control.apacrace import APACRaceSettings
    from ..control.mpc import MPCSettings
    from ..planning.reference import PlannerSettings

    return {"mpc": MPCSettings, "planner": PlannerSettings, "bank": BankBounds, "lookback": LookBackSettings,
            "apacrace": APACRaceSettings}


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
    from ..planning.reference import PlannerSettings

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
        data = tomllib.loads(path.read_text())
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


@dataclass
class RaceResult:
    """The outcome of a race: ``summary`` (dict, as in summary.json) and ``trace`` (column arrays)."""

    summary: dict
    trace: dict
    track: Any = None
    raceline: Any = None


TRACE_COLUMNS = ("t", "x", "y", "psi", "vx", "vy", "omega", "d", "delta", "mu_true", "mu_est",
                 "model_index", "on_track", "step_time_ms", "s", "lap", "v_ref", "deviation",
                 "mpc_cost", "mpc_success", "fallback", "sample_rejected", "obs_substituted")


class _Progress:
    """Terminal progress line (only when the output is a terminal)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()
        self._last = 0.0

    def update(self, t, lap, laps, v, mu_est, mu_true, force=False):
        if not self.enabled:
            return
        now = time.monotonic()
        if force or now - self._last > 0.2:
            self._last = now
            sys.stderr.write(f"\r  t {t:6.2f} s  lap {min(lap + 1, laps)}/{laps}  v {v:4.2f} m/s  "
                             f"mu est {mu_est:5.3f} true {mu_true:5.3f}   ")
            sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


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

    ``observe(k, x_obs) -> x_obs`` (optional, for fault injection) may change the state the
    controller observes at step ``k`` (after the noise of ``settings.state_noise``).
    """
    from ..control.factory import build_controller
    from ..planning import plan_track
    from ..simulation import SimulationError, Simulator, scenario_from_config, scenario_from_name, start_state
    from ..tracks import DEFAULT_TRACK, load_track
    from ..vehicle import ORCA, ORCA_LIMITS

    tables = dict(tables or {})
    validate_tables(tables)
    check_memory(settings)
    track = track if track is not None else load_track(settings.track or DEFAULT_TRACK)
    check_setup(settings, tables, track)
    if "scenario" in tables:
        schedule = scenario_from_config(tables["scenario"])
        scenario_name = getattr(schedule, "name", None) or tables["scenario"].get("kind", "custom")
    else:
        schedule = scenario_from_name(settings.scenario, track.name)
        scenario_name = settings.scenario
    raceline, library = plan_track(track)
    controller = build_controller(settings, tables, track, raceline, library)
    sim = Simulator(ORCA, ORCA_LIMITS, schedule=schedule, track=track, dt=settings.dt,
                    substeps=settings.plant_substeps)
    x0 = start_state(track)
    sim.reset(x0)
    controller.reset(x0)
    rng = np.random.default_rng([settings.seed, 7])
    noise = None if settings.state_noise is None else np.asarray(settings.state_noise, float)
    n_max = settings.run_steps
    cols = {k: [] for k in TRACE_COLUMNS}
    prog = _Progress(progress)
    from ..control.controllers import Observation, Truth

    x, u_prev = x0.copy(), np.zeros(2)
    truth = Truth(sim.true_theta(), sim.true_mu(), sim.params) if controller.needs_truth else None
    end_reason = "time_limit"
    last_progress_t, last_progress_s = 0.0, 0.0
    off_since = spin_since = None
    abort: BaseException | None = None
    t_wall = time.perf_counter()
    try:
        for k in range(n_max):
            x_obs = x if noise is None else x + noise * rng.standard_normal(6)
            if observe is not None:
                x_obs = np.asarray(observe(k, np.array(x_obs, float)), float)
            obs = Observation(t=sim.t, x=x_obs, u_prev=u_prev,
                              truth=truth)
            t0 = time.perf_counter()
            u = controller.step(obs)
            controller.prepare_next()  # the preparation phase (a real car: while waiting for the next state)
            step_time = time.perf_counter() - t0  # the controller's whole work per period
            diag = controller.diagnostics
            try:
                res = sim.step(u)
            except SimulationError as e:
                end_reason = f"simulation_error: {e}"
                break
            x, u_prev = res.x, res.u_applied
            if controller.needs_truth:  # only the Oracle may read the plant's truth
                truth = Truth(sim.true_theta(), sim.true_mu(), sim.params)
            for key, val in (("t", res.t), ("x", x[0]), ("y", x[1]), ("psi", x[2]), ("vx", x[3]), ("vy", x[4]),
                             ("omega", x[5]), ("d", u_prev[0]), ("delta", u_prev[1]), ("mu_true", res.mu_true),
                             ("mu_est", diag.mu_est), ("model_index", diag.model_index), ("on_track", res.on_track),
                             ("step_time_ms", step_time * 1e3), ("s", res.s), ("lap", res.lap),
                             ("v_ref", diag.v_ref), ("deviation", diag.deviation), ("mpc_cost", diag.mpc_cost),
                             ("mpc_success", diag.mpc_success), ("fallback", diag.fallback),
                             ("sample_rejected", diag.sample_rejected),
                             ("obs_substituted", getattr(diag, "obs_substituted", False))):
                cols[key].append(val)
            prog.update(res.t, res.lap, settings.laps, x[3], diag.mu_est, res.mu_true)
            if res.lap >= settings.laps:
                end_reason = "laps_completed"
                break
            if res.s > last_progress_s + 0.05:
                last_progress_t, last_progress_s = res.t, res.s
            elif res.t - last_progress_t > 3.0:
                end_reason = "stuck"
                break
            off_since = None if res.on_track else (res.t - settings.dt if off_since is None else off_since)
            if settings.max_off_track_time > 0 and off_since is not None \
                    and res.t - off_since > settings.max_off_track_time + 1e-9:
                end_reason = "off_track"
                break
            heading = float(track.interpolate(np.array(res.s))[1])
            backwards = abs(math.remainder(float(x[2]) - heading, 2 * math.pi)) > math.pi / 2
            spin_since = None if not backwards else (res.t - settings.dt if spin_since is None else spin_since)
            if settings.max_spin_time > 0 and spin_since is not None \
                    and res.t - spin_since > settings.max_spin_time + 1e-9:
                end_reason = "spun"
                break
    except KeyboardInterrupt as e:
        abort, end_reason = e, "interrupted"
    except Exception as e:  # noqa: BLE001 - kept as a partial result, re-raised as RaceFailed
        abort, end_reason = e, f"error: {type(e).__name__}: {e}"
    finally:
        prog.close()
    n = min(len(v) for v in cols.values())  # an interrupt between two appends leaves a ragged row
    trace = {k: np.asarray(v[:n]) for k, v in cols.items()}
    fallback = trace["fallback"].astype(str) if n else np.zeros(0, str)
    summary = {
        "track": track.name,
        "controller": settings.controller,
        "scenario": scenario_name,
        "seed": settings.seed,
        "bank_size": settings.bank_size if settings.controller == "lla" else None,
        "window": settings.window if settings.controller == "lla" else None,
        "horizon": settings.horizon,
        "laps_target": settings.laps,
    }
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            summary.update(summarize(trace, track.length, settings.dt, settings.laps))
    summary.update({
        "end_reason": end_reason,
        "partial": abort is not None,
        "fallbacks": {f: int(np.sum(fallback == f)) for f in ("shifted", "brake")},
        "substituted_observations": int(np.sum(np.asarray(trace["obs_substituted"], bool))),
        "sim_time_s": float(trace["t"][-1]) if len(trace["t"]) else 0.0,
        "wall_time_s": time.perf_counter() - t_wall,
        "controller_info": getattr(controller, "info", {}),
        "settings": to_dict(settings),
        "llampc_version": __version__,
    })
    result = RaceResult(summary, trace, track, raceline)
    if isinstance(abort, KeyboardInterrupt):
        raise RaceInterrupted(result) from abort
    if abort is not None:
        raise RaceFailed(f"the race stopped at t = {summary['sim_time_s']:.2f} s: {end_reason}", result) from abort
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
