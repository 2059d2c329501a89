"""The closed-loop race: plant + controller on a track under a friction scenario, with the paper's
metrics and the outputs ``summary.json``, ``trace.csv`` and plots.

``RaceSettings`` is the whole configuration of one race (also a TOML file: top-level keys are
the fields below; tables ``[mpc]``, ``[planner]``, ``[bank]``, ``[lookback]``, ``[scenario]``, ``[apacrace]``).
"""

from __future__ import annotations

import dataclasses
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ConfigError, LlampcInputError
from ..settings import from_mapping, in_range, non_negative, one_of, positive, setting, to_dict, validate
from .metrics import summarize
from .outputs import write_csv, write_json

CONTROLLERS = ("lla", "oracle", "nominal", "apacrace")


def _check_noise(v):
    if v is None:
        return None
    if len(v) != 6 or any(x < 0 for x in v):
        return "must be 6 standard deviations >= 0 for [x, y, psi, vx, vy, omega]"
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

    def __post_init__(self):
        validate(self)


def load_config(path) -> tuple[RaceSettings, dict[str, Any]]:
    """Read a TOML race configuration: ``(RaceSettings, tables)`` (tables for mpc/planner/... ).

    Unknown keys and bad values raise :class:`ConfigError` naming the file.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    known_tables = {"mpc", "planner", "bank", "lookback", "scenario", "apacrace"}
    for k in tables:
        if k not in known_tables:
            from ..settings import suggest
            raise ConfigError(f"{path}: unknown table [{k}]{suggest(k, known_tables)}; "
                              f"known: {', '.join(sorted(known_tables))}")
    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    return from_mapping(RaceSettings, top, where=str(path)), tables


@dataclass
class RaceResult:
    """The outcome of a race: ``summary`` (dict, as in summary.json) and ``trace`` (column arrays)."""

    summary: dict
    trace: dict
    track: Any = None
    raceline: Any = None


TRACE_COLUMNS = ("t", "x", "y", "psi", "vx", "vy", "omega", "d", "delta", "mu_true", "mu_est",
                 "model_index", "on_track", "step_time_ms", "s", "lap", "v_ref", "deviation",
                 "mpc_cost", "mpc_success", "fallback", "sample_rejected")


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
             progress: bool = False, track=None) -> RaceResult:
    """Race ``settings.controller`` for ``settings.laps`` laps and return the metrics and trace.

    The race ends when the laps are done, at the time limit, when the car is stuck (no progress for
    3 s), or on a simulation error; ``summary['end_reason']`` says which.
    """
    from ..control.factory import build_controller
    from ..planning import plan_track
    from ..simulation import SimulationError, Simulator, scenario_from_config, scenario_from_name, start_state
    from ..tracks import DEFAULT_TRACK, load_track
    from ..vehicle import ORCA, ORCA_LIMITS

    tables = dict(tables or {})
    track = track if track is not None else load_track(settings.track or DEFAULT_TRACK)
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
    max_time = settings.max_time or 20.0 * settings.laps
    n_max = int(np.ceil(max_time / settings.dt))
    cols = {k: [] for k in TRACE_COLUMNS}
    prog = _Progress(progress)
    from ..control.controllers import Observation, Truth

    x, u_prev = x0.copy(), np.zeros(2)
    truth = Truth(sim.true_params(), sim.true_mu())
    end_reason = "time_limit"
    last_progress_t, last_progress_s = 0.0, 0.0
    t_wall = time.perf_counter()
    for k in range(n_max):
        x_obs = x if noise is None else x + noise * rng.standard_normal(6)
        obs = Observation(t=sim.t, x=x_obs, u_prev=u_prev,
                          truth=truth if controller.needs_truth else None)
        t0 = time.perf_counter()
        u = controller.step(obs)
        step_time = time.perf_counter() - t0
        diag = controller.diagnostics
        try:
            res = sim.step(u)
        except SimulationError as e:
            end_reason = f"simulation_error: {e}"
            break
        x, u_prev = res.x, res.u_applied
        truth = Truth(sim.true_params(), sim.true_mu())
        for key, val in (("t", res.t), ("x", x[0]), ("y", x[1]), ("psi", x[2]), ("vx", x[3]), ("vy", x[4]),
                         ("omega", x[5]), ("d", u_prev[0]), ("delta", u_prev[1]), ("mu_true", res.mu_true),
                         ("mu_est", diag.mu_est), ("model_index", diag.model_index), ("on_track", res.on_track),
                         ("step_time_ms", step_time * 1e3), ("s", res.s), ("lap", res.lap),
                         ("v_ref", diag.v_ref), ("deviation", diag.deviation), ("mpc_cost", diag.mpc_cost),
                         ("mpc_success", diag.mpc_success), ("fallback", diag.fallback),
                         ("sample_rejected", diag.sample_rejected)):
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
    prog.close()
    trace = {k: np.asarray(v) for k, v in cols.items()}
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
    summary.update(summarize(trace, track.length, settings.dt, settings.laps))
    summary.update({
        "end_reason": end_reason,
        "sim_time_s": float(trace["t"][-1]) if len(trace["t"]) else 0.0,
        "wall_time_s": time.perf_counter() - t_wall,
        "controller_info": getattr(controller, "info", {}),
        "settings": to_dict(settings),
        "llampc_version": __version__,
    })
    return RaceResult(summary, trace, track, raceline)


def write_outputs(result: RaceResult, out_dir, plots: bool = True) -> Path:
    """Write ``summary.json``, ``trace.csv`` and (optionally) the plots into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "trace.csv", result.trace)
    if plots and len(result.trace["t"]):
        from .plots import race_plots
        result.summary["plots"] = [p.name for p in race_plots(result, out)]
    write_json(out / "summary.json", result.summary)
    return out
