"""The reproduction sweep: a grid of races run in parallel, resumable, one folder per run.

A grid is a list of :class:`RunSpec` (one race each). :func:`run_sweep` runs the specs that are not
finished yet on a local process pool (``spawn`` start method) or on Ray, and writes every run's result
atomically as soon as it finishes::

    OUT/runs/<run_id>/summary.json   # written last: its presence marks the run as finished
    OUT/runs/<run_id>/trace.csv
    OUT/runs/<run_id>/error.json     # instead, when the run raised (with the traceback)

Rerunning the same grid skips finished runs and retries failed ones; an interrupted sweep loses only
the runs in flight. ``run_id`` is readable (track, scenario, controller, N, W, seed, laps) and ends
with a short hash of the complete race settings, so runs of different settings never collide.

Grids: :func:`paper_grid` (the paper's Tables II/III), :func:`sweep_n_grid` (MPC cost vs bank size
N, paper Fig. 2), :func:`sweep_w_grid` (MPC cost vs look-back window W, paper Fig. 3) and
:func:`prior_sweep_grid` (mu error and laps vs N and W under the paper's honest prior, fixed bank and fit).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ..adaptation.lookback import PLAIN_ESTIMATE
from ..errors import LlampcInputError
from ..progress import progress as progress_reporter
from ..settings import suggest
from .outputs import write_csv, write_json

PAPER_SEEDS = 10
"""Runs per cell of the paper's tables (seeds 0..9)."""
PAPER_LAPS = 3
PAPER_WINDOW = 10
"""Look-back window of the paper: W = 0.2 s = 10 steps of Ts = 0.02 s."""
SWEEP_N_VALUES = tuple(int(v) for v in np.unique(np.round(np.geomspace(10, 20000, 12))))
"""Bank sizes of the N sweep: 12 log-spaced values in 10..20000."""
SWEEP_W_VALUES = (1, 2, 3, 5, 7, 10, 15, 20, 30, 50, 70, 100)
"""Look-back windows of the W sweep [steps], with N = 20000."""
SWEEP_N_QUICK = (10, 100, 1000, 10000)
SWEEP_W_QUICK = (1, 10, 100)

BACKENDS = ("local", "ray")
FILTER_KEYS = ("track", "experiment", "scenario", "controller", "seed", "N", "W", "group")


class SweepError(LlampcInputError):
    """A sweep that cannot start: bad grid, filter, backend or output folder."""


# -- controllers and run specifications ------------------------------------------------------------
@dataclass(frozen=True)
class ControllerSpec:
    """A column of the tables: ``key`` (``oracle``, ``lla20k``, ...), the controller name of
    :class:`~llampc.experiments.runner.RaceSettings` and, for ``lla``, the bank size N."""

    key: str
    controller: str
    bank_size: int | None = None
    label: str = ""
    settings: dict = field(default_factory=dict)
    """RaceSettings fields of this column, over the grid's (e.g. the paper's ``model_top_k = 1``)."""
    tables: dict = field(default_factory=dict)
    """Config tables of this column, merged per table over the grid's (e.g. ``{"planner": {...}}``)."""


def lla_key(n: int) -> str:
    """``lla20k`` for N = 20000, ``lla10k`` for 10000, ``lla50`` for 50."""
    return f"lla{n // 1000}k" if n >= 1000 and n % 1000 == 0 else f"lla{n}"


PAPER_METHOD_TABLES = {"planner": {"reference": "min-curvature"}}
PAPER_METHOD_SETTINGS = {"model_top_k": 1, "gamma": 0.3}
PAPER_METHOD_LOOKBACK = dict(PLAIN_ESTIMATE)
"""The paper's method, our defaults before the min-time reference: the minimum-curvature line with its
speed profile, the MPC on the window's argmin model as it is (:data:`PAPER_METHOD_LOOKBACK`: not the
slow estimate and friction-scaled model of today's defaults), the friction estimate smoothed with
gamma 0.3."""


HONEST_PRIOR_TABLES = {"bank": {"prior": "paper"}, "refine": {"enabled": True}}
"""LLA-MPC under the paper's honest prior (all eight parameters in [0.1, 2.5] x nominal) with the
bank's selection refined by a fit (llampc.adaptation.fit)."""


def paper_controllers(bank_sizes: Sequence[int] = (20000, 10000), min_curvature: bool = False,
                      honest_prior: bool = False) -> tuple[ControllerSpec, ...]:
    """The table columns: oracle, LLA-MPC at each bank size, APACRace, nominal (ours, not in the paper);
    with ``honest_prior`` also LLA-MPC (first bank size) under :data:`HONEST_PRIOR_TABLES` (key
    ``lla20k-prior``); with ``min_curvature`` the Oracle and LLA-MPC (first bank size) in the paper's
    method (:data:`PAPER_METHOD_TABLES`, :data:`PAPER_METHOD_SETTINGS`), keys ``oracle-mc``, ``lla20k-mc``."""
    out = [ControllerSpec("oracle", "oracle", None, "Oracle")]
    for n in bank_sizes:
        out.append(ControllerSpec(lla_key(n), "lla", int(n), f"LLA-MPC N={n}"))
    out += [ControllerSpec("apacrace", "apacrace", None, "APACRace"),
            ControllerSpec("nominal", "nominal", None, "Nominal MPC")]
    if honest_prior:
        n = int(bank_sizes[0])
        out.append(ControllerSpec(lla_key(n) + "-prior", "lla", n, f"LLA-MPC N={n} (prior paper, fit)",
                                  tables=HONEST_PRIOR_TABLES))
    if min_curvature:
        out += [ControllerSpec("oracle-mc", "oracle", None, "Oracle (min-curvature)", tables=PAPER_METHOD_TABLES),
                ControllerSpec(lla_key(bank_sizes[0]) + "-mc", "lla", int(bank_sizes[0]),
                               f"LLA-MPC N={bank_sizes[0]} (min-curvature)", settings=PAPER_METHOD_SETTINGS,
                               tables={**PAPER_METHOD_TABLES, "lookback": PAPER_METHOD_LOOKBACK})]
    keys = [c.key for c in out]
    if len(set(keys)) != len(keys):
        raise SweepError(f"bank sizes {list(bank_sizes)} give duplicate controller columns")
    return tuple(out)


@dataclass(frozen=True)
class RunSpec:
    """One race of a sweep.

    ``settings`` are keyword arguments of :class:`~llampc.experiments.runner.RaceSettings`
    (``track`` is the CSV path or built-in name), ``tables`` the optional ``[mpc]``/``[planner]``/...
    tables. ``track`` is the track's short name, ``controller_key`` the table column, ``group`` which
    grid the run belongs to (``paper``, ``sweep-n``, ``sweep-w``).
    """

    track: str
    scenario: str
    controller_key: str
    seed: int
    settings: dict
    tables: dict = field(default_factory=dict)
    group: str = "paper"

    @property
    def controller(self) -> str:
        return self.settings["controller"]

    @property
    def bank_size(self) -> int | None:
        return self.settings.get("bank_size") if self.controller == "lla" else None

    @property
    def window(self) -> int | None:
        return self.settings.get("window") if self.controller == "lla" else None

    @property
    def experiment(self) -> int | None:
        """Paper experiment number (1..3) of the scenario ``paper-expK``, else ``None``."""
        s = self.scenario
        return int(s[-1]) if s.startswith("paper-exp") and s[-1:].isdigit() else None

    def fingerprint(self) -> str:
        """8 hex digits of a hash of everything that defines the race (not the track file's path)."""
        s = dict(self.settings)
        s["track"] = self.track
        blob = json.dumps({"settings": s, "tables": self.tables}, sort_keys=True, default=str)
        return hashlib.sha1(blob.encode()).hexdigest()[:8]

    @property
    def run_id(self) -> str:
        parts = [self.track, self.scenario, self.controller_key]
        if self.controller == "lla":
            parts += [f"N{self.bank_size}", f"W{self.window}"]
        parts += [f"s{self.seed}", f"L{self.settings.get('laps', PAPER_LAPS)}", self.fingerprint()]
        return "-".join(str(p) for p in parts)

    def fields(self) -> dict:
        """The values :func:`filter_grid` matches on."""
        return {"track": self.track, "experiment": self.experiment, "scenario": self.scenario,
                "controller": self.controller_key, "seed": self.seed, "N": self.bank_size,
                "W": self.window, "group": self.group}

    def to_dict(self) -> dict:
        return {"run_id": self.run_id, "track": self.track, "scenario": self.scenario,
                "experiment": self.experiment, "controller_key": self.controller_key,
                "controller": self.controller, "bank_size": self.bank_size, "window": self.window,
                "seed": self.seed, "group": self.group, "settings": self.settings, "tables": self.tables}


def _spec(track_name, track_ref, scenario, ctrl: ControllerSpec, seed, laps, window, group, base, tables):
    settings = dict(base or {})
    settings.update(ctrl.settings)
    tables = {k: dict(v) for k, v in (tables or {}).items()}
    for name, table in ctrl.tables.items():
        tables[name] = {**tables.get(name, {}), **table}
    settings.update(track=str(track_ref), controller=ctrl.controller, scenario=scenario, laps=int(laps),
                    seed=int(seed))
    if ctrl.controller == "lla":
        settings.update(bank_size=int(ctrl.bank_size), window=int(window))
    else:
        settings.pop("bank_size", None)
        settings.pop("window", None)
    return RunSpec(track_name, scenario, ctrl.key, int(seed), settings, dict(tables or {}), group)


def paper_grid(tracks: dict[str, str], seeds: Iterable[int] = range(PAPER_SEEDS), *,
               experiments: Sequence[int] = (1, 2, 3), controllers: Sequence[ControllerSpec] | None = None,
               laps: int = PAPER_LAPS, window: int = PAPER_WINDOW, base: dict | None = None,
               tables: dict | None = None) -> list[RunSpec]:
    """The grid of the paper's tables: tracks x experiments x controllers x seeds.

    ``tracks`` maps a short name (``ethz``) to what :func:`~llampc.tracks.load_track` accepts (a CSV
    path or a built-in name); ``base`` holds further ``RaceSettings`` fields for every run.
    """
    from .paper import EXPERIMENTS

    controllers = paper_controllers() if controllers is None else controllers
    out = []
    for name, ref in tracks.items():
        for e in experiments:
            if e not in EXPERIMENTS:
                raise SweepError(f"experiment {e!r}: the paper has experiments 1, 2, 3")
            for c in controllers:
                for seed in seeds:
                    out.append(_spec(name, ref, EXPERIMENTS[e], c, seed, laps, window, "paper", base, tables))
    return out


def sweep_n_grid(track: tuple[str, str], seeds: Iterable[int], ns: Sequence[int] = SWEEP_N_VALUES, *,
                 scenario: str = "paper-exp1", laps: int = PAPER_LAPS, window: int = PAPER_WINDOW,
                 base: dict | None = None, tables: dict | None = None) -> list[RunSpec]:
    """LLA-MPC at each bank size ``ns`` (MPC cost vs N, paper Fig. 2); ``track = (name, ref)``."""
    return [_spec(track[0], track[1], scenario, ControllerSpec(lla_key(n), "lla", int(n)), seed, laps,
                  window, "sweep-n", base, tables) for n in ns for seed in seeds]


def sweep_w_grid(track: tuple[str, str], seeds: Iterable[int], ws: Sequence[int] = SWEEP_W_VALUES, *,
                 bank_size: int = 20000, scenario: str = "paper-exp1", laps: int = PAPER_LAPS,
                 base: dict | None = None, tables: dict | None = None) -> list[RunSpec]:
    """LLA-MPC (N = ``bank_size``) at each look-back window ``ws`` [steps] (paper Fig. 3)."""
    c = ControllerSpec(lla_key(bank_size), "lla", int(bank_size))
    return [_spec(track[0], track[1], scenario, c, seed, laps, int(w), "sweep-w", base, tables)
            for w in ws for seed in seeds]


PRIOR_SWEEP_N_VALUES = (100, 1000, 10000, 20000, 100000, 1000000)
"""Bank sizes of the honest-prior N sweep (:func:`prior_sweep_grid`)."""
PRIOR_SWEEP_W_VALUES = (1, 3, 10, 30, 100)
"""Look-back windows of the honest-prior W sweep [steps]."""
PRIOR_SWEEP_N_QUICK = (100, 20000)
PRIOR_SWEEP_W_QUICK = (3, 10)
PRIOR_SWEEP_SEEDS = 3
"""Seeds per point of the honest-prior sweeps (at most; fewer when ``--runs`` asks for fewer)."""
PRIOR_SWEEP_BIG_N = 100_000
"""Bank sizes above this race one seed only in the honest-prior sweeps (a race at N = 1e6 takes about
15 times as long as one at 2e4)."""
PRIOR_SWEEP_SCENARIO = "paper-exp2"
"""The honest-prior sweeps race the sudden drop: the fit must find mu from the start and again after it."""
PRIOR_FIXED_SETTINGS = {"mu_top_k": 1, "model_top_k": 1}
"""The paper's estimator on the fixed bank: mu and the MPC's model from the window's argmin (K = 1)."""
PRIOR_FIXED_TABLES = {"bank": {"prior": "paper"}, "lookback": {"mu_correct": "off"}}
"""The fixed bank's tables: the honest prior, and the argmin model as it is (no local correction,
``[lookback] mu_correct``: the column shows what the bank alone gives)."""


def prior_controllers(bank_size: int) -> tuple[ControllerSpec, ControllerSpec]:
    """The two LLA-MPC columns of the honest-prior sweeps at bank size ``bank_size``: the fixed bank with
    the paper's estimator (key ``lla20k-prior-fixed``) and the fit (:data:`HONEST_PRIOR_TABLES`, key
    ``lla20k-prior``, the same runs as the paper grid's column of that name)."""
    key = lla_key(bank_size) + "-prior"
    return (ControllerSpec(key + "-fixed", "lla", int(bank_size), f"LLA-MPC N={bank_size} (prior paper, fixed bank)",
                           settings=PRIOR_FIXED_SETTINGS, tables=PRIOR_FIXED_TABLES),
            ControllerSpec(key, "lla", int(bank_size), f"LLA-MPC N={bank_size} (prior paper, fit)",
                           tables=HONEST_PRIOR_TABLES))


def prior_sweep_grid(track: tuple[str, str], seeds: Iterable[int], ns: Sequence[int] = PRIOR_SWEEP_N_VALUES,
                     ws: Sequence[int] = PRIOR_SWEEP_W_VALUES, *, bank_size: int = 20000,
                     scenario: str = PRIOR_SWEEP_SCENARIO, laps: int = PAPER_LAPS, window: int = PAPER_WINDOW,
                     big_n: int = PRIOR_SWEEP_BIG_N, base: dict | None = None,
                     tables: dict | None = None) -> list[RunSpec]:
    """mu error and laps against N (group ``sweep-prior-n``, window ``window``) and W (``sweep-prior-w``,
    N = ``bank_size``) under the paper's honest prior, fixed bank and fit side by side
    (:func:`prior_controllers`), with the Oracle of the cell (seed 0) in each group; bank sizes above
    ``big_n`` race the first seed only. The largest banks come first (the slowest races start first)."""
    seeds = list(seeds)
    oracle = ControllerSpec("oracle", "oracle", None, "Oracle")
    out = []
    for group, values in (("sweep-prior-n", sorted(ns, reverse=True)), ("sweep-prior-w", list(ws))):
        out.append(_spec(track[0], track[1], scenario, oracle, seeds[0], laps, window, group, base, tables))
        for v in values:
            n, w = (int(v), window) if group == "sweep-prior-n" else (bank_size, int(v))
            for c in prior_controllers(n):
                for seed in (seeds[:1] if n > big_n else seeds):
                    out.append(_spec(track[0], track[1], scenario, c, seed, laps, w, group, base, tables))
    return out


def dedupe(grid: Iterable[RunSpec], across_groups: bool = False) -> list[RunSpec]:
    """The grid without repeated specs, in first-seen order.

    By default a run shared by two groups (the paper's LLA-MPC N=20000 race on ETHZ, experiment 1,
    is also a point of the N and W sweeps) is kept once per group, so each group's report finds it;
    with ``across_groups`` each ``run_id`` is kept once (what is executed).
    """
    seen, out = set(), []
    for s in grid:
        key = s.run_id if across_groups else (s.group, s.run_id)
        if key not in seen:
            seen.add(key)
            out.append(s)
    return out


def parse_filters(texts: Iterable[str] | None) -> dict[str, set[str]]:
    """``["track=ethz,controller=lla20k", "controller=oracle"]`` -> ``{key: {values}}``.

    Values of one key are alternatives (OR), different keys must all match (AND); ``a|b`` also lists
    alternatives. Keys: ``track, experiment, scenario, controller, seed, N, W, group``.
    """
    out: dict[str, set[str]] = {}
    for text in texts or ():
        for item in str(text).split(","):
            item = item.strip()
            if not item:
                continue
            if "=" not in item:
                raise SweepError(f"--only {item!r}: expected KEY=VALUE with KEY one of {', '.join(FILTER_KEYS)}")
            k, v = (p.strip() for p in item.split("=", 1))
            keys = {x.lower(): x for x in FILTER_KEYS}
            if k.lower() not in keys:
                raise SweepError(f"--only: unknown key {k!r}{suggest(k, FILTER_KEYS)}; "
                                 f"known: {', '.join(FILTER_KEYS)}")
            if not v:
                raise SweepError(f"--only {item!r}: empty value")
            out.setdefault(keys[k.lower()], set()).update(x.strip() for x in v.split("|") if x.strip())
    return out


def _matches(value, wanted: set[str], key: str) -> bool:
    if value is None:
        return False
    if key == "controller":  # "lla" matches every bank size
        return str(value) in wanted or any(w == "lla" and str(value).startswith("lla") for w in wanted)
    if key == "experiment":
        return str(value) in {w.removeprefix("paper-exp").removeprefix("exp") for w in wanted}
    return str(value).lower() in {w.lower() for w in wanted}


def filter_grid(grid: Sequence[RunSpec], filters: dict[str, set[str]]) -> list[RunSpec]:
    """The runs of ``grid`` matching every filter of :func:`parse_filters`.

    A filter value that matches no run of the grid raises :class:`SweepError` naming it.
    """
    if not filters:
        return list(grid)
    for key, values in filters.items():
        for v in values:
            if not any(_matches(s.fields()[key], {v}, key) for s in grid):
                present = sorted({str(s.fields()[key]) for s in grid if s.fields()[key] is not None})
                raise SweepError(f"--only {key}={v}: matches no run of the grid; {key} values: "
                                 f"{', '.join(present) or 'none'}")
    return [s for s in grid if all(_matches(s.fields()[k], vs, k) for k, vs in filters.items())]


# -- running one race --------------------------------------------------------------------------------
_TRACK_CACHE: dict = {}


def race_run_fn(spec: RunSpec):
    """The real race of ``spec``: :func:`~llampc.experiments.runner.run_race` (tracks cached per process)."""
    from ..tracks import load_track
    from .runner import RaceSettings, run_race

    ref = spec.settings["track"]
    if ref not in _TRACK_CACHE:
        _TRACK_CACHE[ref] = load_track(ref)
    return run_race(RaceSettings(**spec.settings), spec.tables, track=_TRACK_CACHE[ref])


def run_dir(out, spec_or_id) -> Path:
    rid = spec_or_id if isinstance(spec_or_id, str) else spec_or_id.run_id
    return Path(out) / "runs" / rid


def run_status(out, spec) -> str:
    """``done`` (summary.json present), ``failed`` (error.json present) or ``pending``."""
    d = run_dir(out, spec)
    if (d / "summary.json").is_file():
        return "done"
    if (d / "error.json").is_file():
        return "failed"
    return "pending"


def execute_run(spec: RunSpec, out, run_fn: Callable | None = None) -> dict:
    """Run one race and write its files atomically; never raises for a failing race.

    On success ``trace.csv`` and then ``summary.json`` (the summary gains ``run_id`` and ``spec``); on
    an exception ``error.json`` with the traceback. Returns ``{run_id, status, wall_s, error}``.
    ``KeyboardInterrupt`` is not caught.
    """
    run_fn = race_run_fn if run_fn is None else run_fn
    d = run_dir(out, spec)
    t0 = time.perf_counter()
    try:
        result = run_fn(spec)
        summary = dict(result.summary)
        summary["run_id"] = spec.run_id
        summary["spec"] = spec.to_dict()
        d.mkdir(parents=True, exist_ok=True)
        write_csv(d / "trace.csv", result.trace)
        write_json(d / "summary.json", summary)
        try:
            (d / "error.json").unlink()
        except FileNotFoundError:
            pass
        return {"run_id": spec.run_id, "status": "done", "wall_s": time.perf_counter() - t0, "error": None}
    except Exception as e:  # recorded, the sweep goes on
        msg = f"{type(e).__name__}: {e}".splitlines()[0] if str(e) else type(e).__name__
        write_json(d / "error.json", {"run_id": spec.run_id, "error": msg,
                                      "traceback": traceback.format_exc(), "spec": spec.to_dict(),
                                      "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        return {"run_id": spec.run_id, "status": "failed", "wall_s": time.perf_counter() - t0, "error": msg}


def _record_crash(spec: RunSpec, out, message: str) -> dict:
    write_json(run_dir(out, spec) / "error.json", {"run_id": spec.run_id, "error": message, "traceback": "",
                                                   "spec": spec.to_dict(),
                                                   "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    return {"run_id": spec.run_id, "status": "failed", "wall_s": 0.0, "error": message}


# -- backends ----------------------------------------------------------------------------------------
def _worker_init(bank_threads: int | None = None) -> None:
    # Ctrl-C goes to the whole process group: the driver handles it and stops the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if bank_threads is not None:
        from ..control.factory import BANK_THREADS_ENV

        os.environ.setdefault(BANK_THREADS_ENV, str(bank_threads))


def worker_bank_threads(workers: int) -> int:
    """Bank-kernel threads per worker process: the cores this process may use, shared out."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, workers))


def _terminate_pool(ex) -> None:
    procs = list(getattr(ex, "_processes", {}).values()) if getattr(ex, "_processes", None) else []
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        try:
            p.terminate()
        except Exception:
            pass
    for p in procs:
        try:
            p.join(timeout=5)
        except Exception:
            pass


def _run_local(todo: list[RunSpec], out, run_fn, workers: int, on_result) -> None:
    if workers <= 1:
        for spec in todo:
            on_result(execute_run(spec, out, run_fn))
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = deque(todo)
    attempts: dict[str, int] = {}
    ctx = mp.get_context("spawn")
    while queue:
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                                 initargs=(worker_bank_threads(workers),))
        running: dict = {}
        broken = False
        try:
            while queue or running:
                while queue and len(running) < 2 * workers and not broken:
                    spec = queue.popleft()
                    try:
                        running[ex.submit(execute_run, spec, out, run_fn)] = spec
                    except BrokenProcessPool:
                        queue.appendleft(spec)
                        broken = True
                if not running:
                    break
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    spec = running.pop(fut)
                    try:
                        on_result(fut.result())
                    except BrokenProcessPool:
                        # A worker died (e.g. a segfault): retry the affected runs once in a fresh pool.
                        broken = True
                        attempts[spec.run_id] = attempts.get(spec.run_id, 0) + 1
                        if attempts[spec.run_id] >= 2:
                            on_result(_record_crash(spec, out, "worker process died (BrokenProcessPool)"))
                        else:
                            queue.append(spec)
                    except Exception as e:  # e.g. run_fn not picklable
                        on_result(_record_crash(spec, out, f"{type(e).__name__}: {e}"))
                if broken and not running:
                    break
        except BaseException:
            _terminate_pool(ex)
            raise
        ex.shutdown(wait=True)


def _run_ray(todo: list[RunSpec], out, run_fn, workers: int, on_result, address: str | None) -> None:
    try:
        import ray
    except ImportError:
        raise SweepError("--backend ray needs Ray: pip install 'llampc[ray]' (or pip install 'ray[default]')") from None
    if not ray.is_initialized():
        _ray_init(ray, workers, address)
    remote = ray.remote(num_cpus=1, max_retries=1)(execute_run)
    out_s = str(Path(out).resolve())
    refs = {}
    queue = deque(todo)
    limit = 2 * max(1, workers)
    try:
        while queue or refs:
            while queue and len(refs) < limit:
                spec = queue.popleft()
                refs[remote.remote(spec, out_s, run_fn)] = spec
            ready, _ = ray.wait(list(refs), num_returns=1)
            for r in ready:
                spec = refs.pop(r)
                try:
                    on_result(ray.get(r))
                except Exception as e:  # worker died / task could not run
                    on_result(_record_crash(spec, out, f"ray: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"))
    except BaseException:
        for r in refs:
            try:
                ray.cancel(r, force=True)
            except Exception:
                pass
        raise


def _ray_init(ray, workers: int, address: str | None) -> None:
    """Connect to the Ray cluster at ``address``, or start a local one of ``workers`` CPUs.

    Local workers inherit the environment of the Ray processes started here: they get the driver's
    import path (for run functions defined outside the package, e.g. in tests) and, one CPU per
    task, one bank-kernel thread (see ``control.factory.BANK_THREADS_ENV``); the driver's own
    environment is restored afterwards.
    """
    from ..control.factory import BANK_THREADS_ENV

    kw: dict[str, Any] = {"ignore_reinit_error": True, "log_to_driver": False}
    if address:
        ray.init(address=address, **kw)
        return
    saved = {k: os.environ.get(k) for k in ("PYTHONPATH", BANK_THREADS_ENV)}
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p and os.path.isdir(p))
    os.environ.setdefault(BANK_THREADS_ENV, "1")
    try:
        ray.init(num_cpus=max(1, workers), include_dashboard=False, **kw)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# -- the sweep ---------------------------------------------------------------------------------------
@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did: runs executed now, skipped (already finished), failed now."""

    grid: list[RunSpec]
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    errors: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0


def run_sweep(grid: Sequence[RunSpec], out, *, run_fn: Callable | None = None, workers: int = 1,
              backend: str = "local", ray_address: str | None = None, progress: bool | None = None,
              rerun: bool = False) -> SweepOutcome:
    """Run every unfinished race of ``grid`` and write ``OUT/runs/<run_id>/`` for each.

    ``run_fn(spec) -> RaceResult``-like (``.summary`` dict, ``.trace`` dict of columns); default
    :func:`race_run_fn`. It must be picklable (a module-level function) for ``workers > 1`` and Ray.
    ``workers <= 1`` with the local backend runs in this process. Finished runs (``summary.json``) are
    skipped unless ``rerun``; failed runs are retried. ``progress``: report on stderr (a bar on a
    terminal, lines in a log, :func:`llampc.progress.progress`) unless ``False``.
    Ctrl-C stops the workers and raises ``KeyboardInterrupt``; finished runs stay on disk.
    """
    if backend not in BACKENDS:
        raise SweepError(f"backend {backend!r}: must be one of {', '.join(BACKENDS)}")
    if workers < 1:
        raise SweepError(f"workers = {workers}: must be >= 1")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out}: exists and is not a folder")
    (out / "runs").mkdir(parents=True, exist_ok=True)
    grid = dedupe(grid, across_groups=True)
    outcome = SweepOutcome(list(grid))
    todo = []
    for spec in grid:
        if not rerun and run_status(out, spec) == "done":
            outcome.skipped.append(spec.run_id)
        else:
            todo.append(spec)
    t0 = time.perf_counter()

    def status() -> str:
        done = f", +{len(outcome.skipped)} already done" if outcome.skipped else ""
        return f"{len(outcome.failed)} failed{done}"

    with progress_reporter(len(todo), "sweep", unit="runs", status=status, enabled=progress is not False) as bar:
        def on_result(r: dict) -> None:
            outcome.ran.append(r["run_id"])
            if r["status"] == "failed":
                outcome.failed.append(r["run_id"])
                outcome.errors[r["run_id"]] = r["error"]
            bar.update(1)

        try:
            if backend == "ray":
                _run_ray(todo, out, run_fn, workers, on_result, ray_address)
            else:
                _run_local(todo, out, run_fn, workers, on_result)
        finally:
            outcome.wall_s = time.perf_counter() - t0
    return outcome
