"""Real-time benchmark of the controllers (``llampc bench``): per-step controller time, broken down by
phase, setup time and peak memory, for several configurations measured side by side.

One process, one run: every configuration drives its own closed loop (plant + controller, the
pieces of :func:`llampc.experiments.runner.run_race`) on the same track and friction scenario, and
the loops are stepped *interleaved* (a fresh random order of the configurations each step, from a
seeded generator), so machine load hits all of them alike. After ``warmup`` steps, ``steps``
steps are timed (``time.perf_counter`` wall time and ``time.process_time`` CPU time of the
``controller.step`` call) and split into the phases the controllers report in
``diagnostics.timings``: ``bank`` (bank prediction), ``window`` (window sum / argmin / mu),
``planner``, ``mpc`` (NMPC solve), ``other``, and ``prep``: the wall time of
``controller.prepare_next()``, the preparation phase, called after each step outside its timed region
(LLA-MPC's look-back prediction for the next step, :meth:`~llampc.adaptation.LookBack.prepare`; as
the race runner calls it). So ``median`` is the feedback latency (observation in, input out), the
figure real-time iteration MPC quotes; ``total`` (the median of step + prep) is the controller's work
per control period.

Setup time (bank sampling + solver construction, ``build_controller``) is measured in the main
process; peak memory (``resource.getrusage`` max RSS) of one configuration needs a process of its
own, so with ``memory=True`` every configuration is also built and stepped a few times in a
subprocess that reports its max RSS and its setup time.

Configuration names: ``lla-<N>`` (LLA-MPC with a bank of ``N`` models; ``1e6``-style or plain
integers), ``oracle``, ``nominal``, ``apacrace``. A prefix ``hifi-`` (``hifi-lla-1e4``, ``hifi-oracle``,
``hifi-nominal``) benchmarks the high-fidelity race instead: the full-size car on the CommonRoad
multibody plant on a TUM circuit (default Norisring), as :func:`llampc.experiments.highfidelity.race_settings`
builds it; the loops of one run are all ORCA or all high-fidelity.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import LlampcInputError
from ..tracks.io import shared_file

DEFAULT_CONFIGS = ("lla-1e3", "lla-1e4", "lla-2e4", "lla-1e5", "lla-1e6", "oracle", "nominal", "apacrace")
"""The configurations of a full ``llampc bench``."""
QUICK_CONFIGS = ("lla-100", "oracle")
"""The configurations of ``llampc bench --quick``."""
PHASES = ("bank", "window", "planner", "mpc", "other")
"""Phases of a controller step (keys of ``StepDiagnostics.timings``); they add up to the step time.
The preparation phase after the step (``Controller.prepare_next``, outside the step's timing) is
reported apart: ``prep_ms`` in the report, column ``prep`` in the table; ``total_ms`` is step + prep."""
SHARED_TRACK = shared_file("tracks", "ethz.csv")
"""The paper's ETHZ track in the shared data folder (:func:`llampc.tracks.shared_dir`), or None."""
HIFI_PREFIX = "hifi-"
"""Prefix of a high-fidelity configuration (``hifi-lla-1e4``): the multibody plant, the full-size car."""
HIFI_TRACK = shared_file("tracks", "tum", "Norisring.csv")
"""The default circuit of the high-fidelity configurations (TUM's Norisring), or None."""
HIFI_SCENARIO = "linear-decay"
HIFI_PLANT = "commonroad-mb"


@dataclass(frozen=True)
class BenchConfig:
    """One configuration: ``controller`` and, for ``lla``, the bank size ``bank_size``."""

    name: str
    controller: str
    bank_size: int = 0
    mpc: tuple = ()
    """``[mpc]`` settings of this configuration only, ``((key, value), ...)``."""
    lookback: tuple = ()
    """``[lookback]`` settings of this configuration only, ``((key, value), ...)``."""
    other: tuple = ()
    """``[refine]`` and ``[bank]`` settings of this configuration only, ``((table, key, value), ...)``."""
    plant: str = "orca"
    """``orca``, or ``commonroad-mb`` for a ``hifi-`` configuration (the high-fidelity race's car)."""


def parse_value(text: str):
    """``"true"``/``"false"`` -> bool, then int, float, else the string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text.strip()


def parse_config(name: str) -> BenchConfig:
    """``"lla-1e6"`` -> ``BenchConfig("lla-1e6", "lla", 1000000)``; ``"oracle"`` etc. as they are;
    a suffix ``/key=value,key=value`` sets ``[mpc]`` settings for this configuration only
    (``"lla-2e4/hpipm_warm_start=false"``: HPIPM started cold); a key
    ``lookback.KEY`` sets the ``[lookback]`` setting ``KEY`` instead
    (``"lla-2e4/lookback.prepare_ahead=false"``: no look-back preparation phase); ``refine.KEY`` and
    ``bank.KEY`` set ``[refine]`` and ``[bank]`` settings (``"lla-2e4/refine.enabled=true,bank.prior=paper"``)."""
    full = str(name).strip()
    name, _, extra = full.partition("/")
    mpc, lookback, other = [], [], []
    for item in filter(None, (t.strip() for t in extra.split(","))):
        if "=" not in item:
            raise LlampcInputError(f"bench configuration {full!r}: expected key=value after '/', got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip()
        if k.startswith("lookback."):
            k = k[len("lookback."):]
            known = _lookback_keys()
            if k not in known:
                raise LlampcInputError(f"bench configuration {full!r}: unknown [lookback] key {k!r}; known: "
                                       f"{', '.join(known)}")
            lookback.append((k, parse_value(v)))
        elif k.startswith(("refine.", "bank.")):
            table, _, key = k.partition(".")
            other.append((table, key, parse_value(v)))
        else:
            mpc.append((k, parse_value(v)))
    if name.startswith(HIFI_PREFIX):
        c = dataclasses.replace(_parse_base(name[len(HIFI_PREFIX):]), name=name, plant=HIFI_PLANT)
        if c.controller == "apacrace":
            raise LlampcInputError(f"bench configuration {name!r}: the high-fidelity race has the configurations "
                                   "hifi-lla-<N>, hifi-oracle and hifi-nominal")
    else:
        c = _parse_base(name)
    if not extra.strip():
        return c
    return dataclasses.replace(c, name=full, mpc=tuple(mpc), lookback=tuple(lookback), other=tuple(other))


def _lookback_keys() -> tuple:
    """Settings of :class:`~llampc.adaptation.LookBackSettings` a ``[lookback]`` table may set (not those a race
    sets at its top level: ``window``, ``backend``, ``dt``)."""
    from ..adaptation import LookBackSettings

    return tuple(f.name for f in dataclasses.fields(LookBackSettings) if f.name not in ("window", "backend", "dt"))


def _parse_base(name: str) -> BenchConfig:
    if name in ("oracle", "nominal", "apacrace"):
        return BenchConfig(name, name)
    if name.startswith("lla-"):
        try:
            n = float(name[4:])
        except ValueError:
            n = float("nan")
        if not (np.isfinite(n) and n >= 1 and n == int(n) and n <= 1e7):
            raise LlampcInputError(f"bench configuration {name!r}: bank size must be an integer 1..1e7")
        return BenchConfig(name, "lla", int(n))
    raise LlampcInputError(f"unknown bench configuration {name!r}; use lla-<N>, oracle, nominal or apacrace "
                           f"(or, on the high-fidelity race, hifi-lla-<N>, hifi-oracle, hifi-nominal)")


def default_track() -> str:
    """``shared/tracks/ethz.csv`` when present, else '' (the default built-in track)."""
    return str(SHARED_TRACK) if SHARED_TRACK is not None else ""


class _Loop:
    """One closed loop: plant + controller from the race runner's pieces."""

    def __init__(self, cfg: BenchConfig, base, tables, track, raceline, library):
        from ..control.factory import build_controller, mpc_settings
        from ..control.models import PredictionModel
        from ..control.mpc import NMPC
        from ..simulation import Simulator, scenario_from_name, start_state
        from ..vehicle import ORCA, ORCA_LIMITS

        self.cfg = cfg
        self.tables = tables = _config_tables(cfg, tables)
        settings = dataclasses.replace(base, controller=cfg.controller,
                                       **({"bank_size": cfg.bank_size} if cfg.controller == "lla" else {}))
        self.settings = settings
        t0 = time.perf_counter()
        self.controller = build_controller(settings, tables, track, raceline, library)
        self.setup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        self.controller.wait_ready()          # a first run compiles the QP builder in the background
        self.jit_wait_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        NMPC(mpc_settings(settings, tables), PredictionModel.from_structure("dynamic", ORCA.fixed), ORCA_LIMITS)
        self.solver_setup_s = time.perf_counter() - t0
        self.sim = Simulator(ORCA, ORCA_LIMITS, schedule=scenario_from_name(settings.scenario, track.name),
                             track=track, dt=settings.dt, substeps=settings.plant_substeps)
        x0 = start_state(track)
        self.x = self.sim.reset(x0)
        self.controller.reset(x0)
        self._start_records()

    def _start_records(self) -> None:
        self.u_prev = np.zeros(2)
        self.wall, self.cpu = [], []
        self.phases = {k: [] for k in PHASES}
        self.prep = []
        self.iterations, self.failures, self.ended = [], 0, ""
        self.mu_est = []

    def step(self, record: bool) -> None:
        from ..control.controllers import Observation, Truth
        from ..simulation import SimulationError

        if self.ended:
            return
        truth = Truth(self.sim.true_theta(), self.sim.true_mu(), self.sim.params) if self.controller.needs_truth else None
        obs = Observation(t=self.sim.t, x=self.x, u_prev=self.u_prev, truth=truth)
        c0, t0 = time.process_time(), time.perf_counter()
        u = self.controller.step(obs)
        t1, c1 = time.perf_counter(), time.process_time()
        self.controller.prepare_next()  # outside the step's timing: the preparation phase, "prep"
        t2 = time.perf_counter()
        d = self.controller.diagnostics
        if record:
            self.wall.append(t1 - t0)
            self.cpu.append(c1 - c0)
            for k in PHASES:
                self.phases[k].append(float(d.timings.get(k, 0.0)))
            self.prep.append(t2 - t1)
            self.failures += int(not d.mpc_success)
            self.mu_est.append(d.mu_est)
        try:
            res = self.sim.step(u)
        except SimulationError as e:
            self.ended = f"simulation_error: {e}"
            return
        self.x, self.u_prev = res.x, res.u_applied


def _config_tables(cfg: BenchConfig, tables: dict) -> dict:
    """``tables`` with the ``[mpc]``, ``[lookback]``, ``[refine]`` and ``[bank]`` settings of ``cfg``."""
    if cfg.mpc:
        tables = dict(tables, mpc=dict(tables.get("mpc", {}), **dict(cfg.mpc)))
    if cfg.lookback:
        tables = dict(tables, lookback=dict(tables.get("lookback", {}), **dict(cfg.lookback)))
    for table, key, value in cfg.other:
        tables = dict(tables, **{table: dict(tables.get(table, {}), **{key: value})})
    return tables


class _HifiLoop(_Loop):
    """A closed loop of the high-fidelity race: the race runner builds the full-size car's controller
    (planning from the plan cache) and the multibody plant (setup time: all of it)."""

    def __init__(self, cfg: BenchConfig, base, tables, track):
        from .highfidelity import race_settings
        from .runner import _build_race

        self.cfg = cfg
        self.tables = _config_tables(cfg, tables)
        self.settings = race_settings(base.track, cfg.controller, base.seed, 100, cfg.bank_size or 10000,
                                      max_time=base.max_time, bank_backend=base.bank_backend,
                                      scenario=base.scenario)
        t0 = time.perf_counter()
        race = _build_race(self.settings, self.tables, track)
        self.setup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        race.controller.wait_ready()
        self.jit_wait_s = time.perf_counter() - t0
        self.solver_setup_s = None
        self.controller, self.sim, self.x = race.controller, race.sim, race.x0.copy()
        self._start_records()


def _make_loop(cfg: BenchConfig, base, tables, track, raceline, library) -> _Loop:
    return _HifiLoop(cfg, base, tables, track) if cfg.plant == HIFI_PLANT else \
        _Loop(cfg, base, tables, track, raceline, library)


def _bench_setup(cfgs: list[BenchConfig], track: str | None, scenario: str | None):
    """``(track, scenario, hifi)`` of a run: the defaults of its kind of configurations (all ORCA or
    all high-fidelity: mixing them is refused)."""
    hifi = {c.plant == HIFI_PLANT for c in cfgs}
    if len(hifi) > 1:
        raise LlampcInputError("bench: hifi- configurations (the multibody plant) and ORCA configurations "
                               "cannot be measured in one run")
    if True in hifi:
        from .hifi_suite import require_extra

        require_extra()
        if track is None and HIFI_TRACK is None:
            raise LlampcInputError("bench: the hifi- configurations need a full-size circuit: shared/tracks/tum/"
                                   "Norisring.csv not found (pass --track CSV)")
        return (str(HIFI_TRACK) if track is None else track), scenario or HIFI_SCENARIO, True
    return (default_track() if track is None else track), scenario or "paper-exp2", False


def _stats_ms(a) -> dict:
    a = np.asarray(a, float) * 1e3
    if a.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan"), "mean": float("nan")}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "mean": float(a.mean())}


def run_bench(configs=DEFAULT_CONFIGS, *, steps: int = 300, warmup: int = 50, track: str | None = None,
              scenario: str | None = None, seed: int = 0, mpc: dict | None = None,
              bank_backend: str = "auto", memory: bool = True, progress=None) -> dict:
    """Measure ``configs`` side by side; returns a JSON-able dict (see :func:`format_table`).

    ``steps`` timed steps after ``warmup`` untimed ones; ``track`` a track name or CSV path
    (None: :func:`default_track`, or :data:`HIFI_TRACK` for ``hifi-`` configurations); ``scenario``
    (None: ``paper-exp2``, or :data:`HIFI_SCENARIO`); ``mpc`` a ``[mpc]`` settings table (e.g. ``{"solver": "sqp"}``);
    ``memory`` also measures each configuration's peak RSS and setup time in a subprocess;
    ``progress(message)`` (optional) is told what is being done.
    """
    from ..control.mpc import MPCSettings
    from ..planning import plan_track
    from ..settings import from_mapping, to_dict
    from ..tracks import DEFAULT_TRACK, load_track
    from .runner import RaceSettings

    if isinstance(steps, bool) or int(steps) < 1 or int(warmup) < 0:
        raise LlampcInputError(f"bench: steps must be >= 1 and warmup >= 0, got {steps}, {warmup}")
    cfgs = [c if isinstance(c, BenchConfig) else parse_config(c) for c in configs]
    if not cfgs:
        raise LlampcInputError("bench: no configuration given")
    say = progress or (lambda message: None)
    track, scenario, hifi = _bench_setup(cfgs, track, scenario)
    tables = {"mpc": dict(mpc)} if mpc else {}
    base = RaceSettings(track=track, scenario=scenario, seed=seed, bank_backend=bank_backend,
                        max_time=1e3, laps=100)
    trk = load_track(track or DEFAULT_TRACK)
    raceline, library = (None, None) if hifi else plan_track(trk)
    loops = []
    for c in cfgs:
        say(f"setting up {c.name}")
        loops.append(_make_loop(c, base, tables, trk, raceline, library))
    t_run = time.perf_counter()
    _step_interleaved(loops, warmup, steps, seed, say)
    results = [_loop_report(lp) for lp in loops]
    if memory:
        for r, c in zip(results, cfgs, strict=True):
            say(f"memory of {c.name}")
            r.update(_memory_subprocess(c, track, scenario, seed, tables, bank_backend))
    _add_ratio_to_oracle(results)
    ms = from_mapping(MPCSettings, dict(tables.get("mpc", {})), where="[mpc]")
    out = {"track": trk.name, "scenario": scenario, "steps": steps, "warmup": warmup, "seed": seed,
           "mpc": to_dict(ms), "run_wall_s": time.perf_counter() - t_run, "results": results}
    if hifi:
        out.update(plant=HIFI_PLANT, period_ms=base.dt * 1e3)
    return out


def _step_interleaved(loops: list[_Loop], warmup: int, steps: int, seed: int, say) -> None:
    """Step every loop ``warmup + steps`` times, in a fresh seeded random order each step
    (recording after the warm-up), so machine load hits all configurations alike."""
    rng = np.random.default_rng([seed, 11])
    for k in range(warmup + steps):
        for i in rng.permutation(len(loops)):
            loops[i].step(record=k >= warmup)
        if (k + 1) % 50 == 0:
            say(f"step {k + 1}/{warmup + steps}")


def _loop_report(lp: _Loop) -> dict:
    """The report entry of one configuration: step, CPU, phase and preparation times, setup."""
    return {"name": lp.cfg.name, "controller": lp.cfg.controller, "bank_size": lp.cfg.bank_size or None,
            "steps": len(lp.wall), "step_ms": _stats_ms(lp.wall), "cpu_ms": _stats_ms(lp.cpu),
            "phases_ms": {k: _stats_ms(v) for k, v in lp.phases.items()}, "prep_ms": _stats_ms(lp.prep),
            "total_ms": _stats_ms(np.add(lp.wall, lp.prep)),
            "setup_s": lp.setup_s, "jit_wait_s": lp.jit_wait_s, "solver_setup_s": lp.solver_setup_s,
            "mpc_failures": lp.failures, "ended": lp.ended or "ok",
            "bank_backend": getattr(lp.controller, "info", {}).get("bank_backend"),
            "mpc_overrides": dict(lp.cfg.mpc), "lookback_overrides": dict(lp.cfg.lookback)}


def _add_ratio_to_oracle(results: list[dict]) -> None:
    """``ratio_to_oracle``: each median step time over the oracle's (when the oracle was measured)."""
    oracle = next((r for r in results if r["name"] in ("oracle", HIFI_PREFIX + "oracle")), None)
    if oracle:
        for r in results:
            r["ratio_to_oracle"] = r["step_ms"]["median"] / oracle["step_ms"]["median"]


def _memory_subprocess(cfg: BenchConfig, track, scenario, seed, tables, bank_backend) -> dict:
    arg = json.dumps({"name": cfg.name, "track": track, "scenario": scenario, "seed": seed, "tables": tables,
                      "bank_backend": bank_backend})
    code = "import sys; from llampc.experiments.bench import _memory_probe; _memory_probe(sys.argv[1])"
    try:
        out = subprocess.run([sys.executable, "-c", code, arg], capture_output=True, text=True, timeout=600)
        line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
        return json.loads(line) if out.returncode == 0 and line else {"memory_error": out.stderr.strip()[-300:]}
    except (subprocess.TimeoutExpired, json.JSONDecodeError) as e:
        return {"memory_error": str(e)[:300]}


def _peak_rss_mb() -> float:
    """Peak resident memory of this process [MB]: ``VmHWM`` (reset by ``exec``, unlike
    ``getrusage``'s max RSS, which a child started by fork + exec inherits from its parent)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _memory_probe(arg: str) -> None:
    """Subprocess entry: build one configuration, step it 20 times, print setup time and peak RSS
    (``peak_rss_mb``; ``setup_rss_mb`` = the part above the process after imports and planning)."""
    from ..planning import plan_track
    from ..tracks import DEFAULT_TRACK, load_track
    from .runner import RaceSettings

    a = json.loads(arg)
    cfg = parse_config(a["name"])
    trk = load_track(a["track"] or DEFAULT_TRACK)
    raceline, library = (None, None) if cfg.plant == HIFI_PLANT else plan_track(trk)
    base = RaceSettings(track=a["track"], scenario=a["scenario"], seed=a["seed"],
                        bank_backend=a["bank_backend"], max_time=1e3, laps=100)
    import casadi  # noqa: F401 - count the library itself in the baseline

    from ..control import factory  # noqa: F401
    rss0 = _peak_rss_mb()
    lp = _make_loop(cfg, base, a["tables"], trk, raceline, library)
    for _ in range(20):
        lp.step(record=True)
    rss = _peak_rss_mb()
    print(json.dumps({"peak_rss_mb": rss, "setup_rss_mb": rss - rss0, "setup_s_subprocess": lp.setup_s}))


def format_table(report: dict) -> str:
    """A readable table of :func:`run_bench`'s report."""
    lines = [f"{report['track']} / {report['scenario']}: {report['steps']} timed steps after "
             f"{report['warmup']} warm-up steps, interleaved; mpc solver {report['mpc']['solver']}"]
    wn = max([10] + [len(r["name"]) for r in report["results"]])
    hdr = (f"{'config':{wn}s} {'median':>7s} {'p99':>7s} {'max':>7s} {'cpu med':>7s} | "
           + " ".join(f"{k:>7s}" for k in PHASES + ("prep",)) + f" {'total':>7s} | {'/oracle':>7s} {'setup s':>7s} {'RSS MB':>7s} {'+MB':>6s} {'fail':>4s}")
    lines += ["step times [ms] (wall, the feedback phase: observation in, input out; 'cpu med' = process time; phases: "
              "median [ms]; 'prep' = the preparation phase after the step, outside its time: LLA's look-back prediction "
              "for the next step; 'total' = median of step + prep, the work per control period); setup s = bank "
              "sampling + solver construction (a QP-builder compile on a first run goes on in the background: "
              "jit_wait_s in --json; timed steps start after it); RSS MB = peak RSS of the configuration in its own process, "
              "+MB = above the process after imports", hdr, "-" * len(hdr)]
    for r in report["results"]:
        s, ph = r["step_ms"], r["phases_ms"]
        rss, drss = r.get("peak_rss_mb"), r.get("setup_rss_mb")
        lines.append(f"{r['name']:{wn}s} {s['median']:7.3f} {s['p99']:7.3f} {s['max']:7.2f} "
                     f"{r['cpu_ms']['median']:7.3f} | " + " ".join(f"{ph[k]['median']:7.3f}" for k in PHASES)
                     + f" {r.get('prep_ms', {}).get('median', float('nan')):7.3f}"
                     + f" {r.get('total_ms', {}).get('median', float('nan')):7.3f}"
                     + f" | {r.get('ratio_to_oracle', float('nan')):7.2f} {r['setup_s']:7.2f} "
                     + (f"{rss:7.0f} " if rss is not None else f"{'-':>7s} ") + (f"{drss:6.0f}" if drss is not None else f"{'-':>6s}")
                     + f" {r['mpc_failures']:4d}"
                     + ("" if r["ended"] == "ok" else f"  ({r['ended']})"))
    if report.get("period_ms"):
        lines += _period_lines(report)
    return "\n".join(lines)


def _period_lines(report: dict) -> list[str]:
    """The controller's work per step (step + prep: median, p99, max) against the control period."""
    period = float(report["period_ms"])
    lines = [f"work per step against the {period:.0f} ms control period ({report.get('plant')} plant, "
             "full-size car; step + prep):"]
    for r in report["results"]:
        t = r.get("total_ms", {})
        over = "within" if t.get("p99", math.inf) <= period else "OVER"
        lines.append(f"  {r['name']}: median {t.get('median', math.nan):.3f} ms ({100 * t.get('median', math.nan) / period:.1f} %), "
                     f"p99 {t.get('p99', math.nan):.3f} ms, max {t.get('max', math.nan):.2f} ms: p99 {over} the period")
    return lines


__all__ = ["BenchConfig", "DEFAULT_CONFIGS", "PHASES", "QUICK_CONFIGS", "default_track", "format_table",
           "parse_config", "run_bench"]
