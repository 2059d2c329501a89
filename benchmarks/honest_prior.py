"""LLA-MPC under the paper's honest prior (issue 15): friction error, laps against the Oracle, off track.

Grid over tracks x paper experiments x seeds for named configurations (below), each against the Oracle
of the same cell (the Oracle has no random choice: one race per cell). Printed per configuration and
cell, averaged over the seeds (worst seed in brackets):

* ``err2``: race-mean |mu_est - mu_true| from 2 s after the start;
* ``errD``: mean |mu error| from 0.5 s after the friction change has ended (the sudden drop's last
  step; the gradual decrease: its onset);
* ``lap%``: the largest lap-time difference to the Oracle's lap [%] (> 0: slower);
* ``off``: time off track [s].

Usage::

    python benchmarks/honest_prior.py                          # 3 seeds, configurations before/after
    python benchmarks/honest_prior.py --seeds 10               # the full grid
    python benchmarks/honest_prior.py --configs default default-refine --base current
    python benchmarks/honest_prior.py --sweep-n 100 1000 20000 100000 1000000 --tracks ethz --exps 2 --seeds 1
    python benchmarks/honest_prior.py --sweep-w 5 10 20 40 --tracks ethz --exps 2 --seeds 1

``--base mintime`` (default) races every configuration with ``[planner] reference = "min-time"`` and
``model_top_k = 100``; ``--base current`` with the package defaults. Races run one at a time.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from llampc.experiments.metrics import change_end
from llampc.experiments.runner import RaceSettings, run_race

SHARED = os.environ.get("LLAMPC_SHARED", "/work/shared")
TRACKS = {"ethz": f"{SHARED}/tracks/ethz.csv", "ethzmobil": f"{SHARED}/tracks/ethzmobil.csv"}

CONFIGS = {
    "before": {"bank": {"prior": "paper"}},
    "after": {"bank": {"prior": "paper"}, "refine": {"enabled": True}},
    "after-lm1": {"bank": {"prior": "paper"}, "refine": {"enabled": True, "lm_every": 1}},
    "particles": {"bank": {"prior": "paper"}, "refine": {"enabled": True, "method": "particles", "memory": 50.0}},
    "default": {},
    "default-refine": {"refine": {"enabled": True}},
    "paper-topk1": {"bank": {"prior": "paper"}, "_top": {"mu_top_k": 1, "model_top_k": 1}},
}
"""Configuration name -> race tables (``_top``: top-level race settings)."""

BASES = {"mintime": ({"model_top_k": 100}, {"planner": {"reference": "min-time"}}), "current": ({}, {})}


def race(track: str, exp: int, controller: str, seed: int, config: dict, base: str, **top):
    """One race: its summary and trace."""
    base_top, base_tables = BASES[base]
    tables = {k: dict(v) for k, v in base_tables.items()}
    for k, v in config.items():
        if k != "_top":
            tables.setdefault(k, {}).update(v)
    kw = dict(base_top, **config.get("_top", {}), **top)
    if controller != "lla":
        kw = {k: v for k, v in kw.items() if k not in ("mu_top_k", "model_top_k", "bank_size", "window")}
        tables = {k: v for k, v in tables.items() if k in ("planner", "mpc")}
    s = RaceSettings(track=TRACKS[track], scenario=f"paper-exp{exp}", controller=controller, seed=seed, **kw)
    r = run_race(s, tables)
    return r.summary, r.trace


def metrics(summary: dict, trace: dict, oracle: dict) -> dict:
    """``err2``, ``errD``, ``lap%``, ``off`` (see the module docstring) and the mean ``mu_std``."""
    t, est, true = trace["t"], trace["mu_est"], trace["mu_true"]
    err = np.abs(est - true)
    end = change_end(t, true)
    laps, ref = summary["lap_times_s"], oracle["lap_times_s"]
    lap = max((a / b - 1) * 100 for a, b in zip(laps, ref, strict=False)) if laps else float("nan")
    if len(laps) < len(ref):
        lap = float("inf")
    std = trace.get("mu_std")
    return {"err2": float(np.nanmean(err[t >= 2.0])),
            "errD": float(np.nanmean(err[t >= end + 0.5])) if end is not None else float("nan"),
            "lap%": lap, "off": float(summary["violation_time_s"]),
            "std": float(np.nanmean(std[t >= 2.0])) if std is not None else float("nan")}


def grid(args) -> None:
    """The tracks x experiments x seeds grid for every configuration."""
    cells = [(tr, ex) for tr in args.tracks for ex in args.exps]
    print(f"base {args.base}, N = {args.bank_size}, W = {args.window}, seeds {list(range(args.seeds))}")
    print(f"{'config':16s} {'cell':12s} {'err2':>13s} {'errD':>13s} {'lap% vs Oracle':>16s} {'off [s]':>12s}"
          f" {'mu_std':>7s}  Oracle laps [s]")
    totals = {c: [] for c in args.configs}
    for tr, ex in cells:
        osum, _ = race(tr, ex, "oracle", 0, {}, args.base)
        for c in args.configs:
            rows = []
            for seed in range(args.seeds):
                s, tra = race(tr, ex, "lla", seed, CONFIGS[c], args.base, bank_size=args.bank_size,
                              window=args.window)
                rows.append(metrics(s, tra, osum))
            totals[c] += rows
            _print_row(c, f"{tr} exp{ex}", rows, osum["lap_times_s"])
    for c in args.configs:
        _print_row(c, "all cells", totals[c], None)


def _print_row(config: str, cell: str, rows: list, oracle_laps) -> None:
    def col(k, fmt):
        v = np.array([r[k] for r in rows], float)
        worst = np.max(v)
        return f"{np.mean(v):{fmt}} [{worst:{fmt}}]"
    extra = " ".join(f"{x:.2f}" for x in oracle_laps) if oracle_laps else ""
    print(f"{config:16s} {cell:12s} {col('err2', '.3f'):>13s} {col('errD', '.3f'):>13s} "
          f"{col('lap%', '+.2f'):>16s} {col('off', '.2f'):>12s} {np.nanmean([r['std'] for r in rows]):7.3f}  {extra}",
          flush=True)


def sweep(args, what: str, values) -> None:
    """mu error and lap time against N or W for each configuration (one track, exp, seeds as given)."""
    tr, ex = args.tracks[0], args.exps[0]
    osum, _ = race(tr, ex, "oracle", 0, {}, args.base)
    print(f"{tr} exp{ex}, base {args.base}, Oracle laps {[round(x, 2) for x in osum['lap_times_s']]}")
    print(f"{'config':16s} {what:>8s} {'err2':>8s} {'errD':>8s} {'lap%':>8s} {'off':>6s} {'step p99 [ms]':>14s}")
    for c in args.configs:
        for v in values:
            kw = dict(bank_size=args.bank_size, window=args.window)
            kw[what] = v
            rows, p99 = [], []
            for seed in range(args.seeds):
                s, tra = race(tr, ex, "lla", seed, CONFIGS[c], args.base, **kw)
                rows.append(metrics(s, tra, osum))
                p99.append(s["step_time_ms"]["p99"])
            m = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
            print(f"{c:16s} {v:8d} {m['err2']:8.3f} {m['errD']:8.3f} {m['lap%']:+8.2f} {m['off']:6.2f} "
                  f"{np.mean(p99):14.2f}", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["before", "after"], choices=sorted(CONFIGS))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--tracks", nargs="+", default=list(TRACKS), choices=list(TRACKS))
    p.add_argument("--exps", nargs="+", type=int, default=[1, 2, 3], choices=[1, 2, 3])
    p.add_argument("--bank-size", type=int, default=20000)
    p.add_argument("--window", type=int, default=10)
    p.add_argument("--base", default="mintime", choices=list(BASES))
    p.add_argument("--sweep-n", type=int, nargs="+", metavar="N")
    p.add_argument("--sweep-w", type=int, nargs="+", metavar="W")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    if args.sweep_n:
        sweep(args, "bank_size", args.sweep_n)
    elif args.sweep_w:
        sweep(args, "window", args.sweep_w)
    else:
        grid(args)
    print(f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
