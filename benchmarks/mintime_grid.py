"""The minimum-time reference on the paper's grid: Oracle and LLA-MPC (N = 20000) on ETHZ and
ETHZMobil, paper-exp1/2/3, constant grip and constant Df, Dr x 0.6 (``grip-0.6``), LLA-MPC over seeds, with the MPC's model either the
selected model (``model_top_k = 1``, the paper's) or the mean of the K best.

    python benchmarks/mintime_grid.py [--tracks ethz,ethzmobil] [--seeds 10] [--model-top-k 1 100] [--reference min-time]
        [--planner '{"path": "per-mu"}']

The per-mu candidate of benchmarks/README.md ("Per-mu paths at low grip, part 3", F):
``--planner '{"path": "per-mu", "mu_factors": [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4], "allowance": 0.02,
"allowance_low": 0.01, "lateral_speed_ratio": 1.1, "path_start_hold": 1.0}' --model-top-k 100``.

``--tracks`` also takes built-in tracks (oval, kidney, sprint, switchback: no published limit).
Prints one row per (track, scenario, controller): laps (mean over seeds), lap 2 against the
published limit, the LLA / Oracle lap ratio range, the worst time off track, how many runs left
the track, and the runs that did not complete their laps (spun, stuck) with their end reasons.
The min-time library is planned once per track (cached on disk).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from llampc.experiments.runner import RaceSettings, run_race
from llampc.tracks import shared_dir

LIMIT = {"ethz": 7.34, "ethzmobil": 5.32}
"""Time-optimal flying laps at nominal grip [s] (shared/reference/time_optimal_laps.md)."""
LOW_GRIP = {"kind": "sudden", "onset": "t>=0", "factor": 0.6, "duration": 0.03, "name": "grip-0.6"}
"""Scenario ``grip-0.6``: Df, Dr x 0.6 from the second step on (one sudden step of 0.6 at t = 0.02 s)."""
LIMIT_LOW = {"ethz": 8.51, "ethzmobil": 6.09}
"""Time-optimal flying laps at Df, Dr x 0.6 [s] (same source)."""


def race(track: str, controller: str, scenario: str, seed: int, model_top_k: int, planner: dict) -> dict:
    s = RaceSettings(track=track, controller=controller, scenario="constant" if scenario == "grip-0.6" else scenario,
                     laps=3, seed=seed, model_top_k=model_top_k)
    tables = {"planner": dict(planner)}
    if scenario == "grip-0.6":
        tables["scenario"] = LOW_GRIP
    return run_race(s, tables).summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", default="ethz,ethzmobil")
    ap.add_argument("--scenarios", default="constant,grip-0.6,paper-exp1,paper-exp2,paper-exp3")
    ap.add_argument("--reference", default="min-time", choices=["min-time", "min-curvature"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--model-top-k", type=int, nargs="+", default=[1, 100])
    ap.add_argument("--planner", default="{}", help="[planner] table as JSON (its 'reference' wins over --reference)")
    args = ap.parse_args(argv)
    planner = {"reference": args.reference, **json.loads(args.planner)}
    shared = shared_dir()
    print("track      scenario    controller        laps (mean)              lap2/limit  lla/oracle per lap   off max  runs off")
    for name in args.tracks.split(","):
        if name in LIMIT:
            if shared is None:
                sys.exit("needs the paper tracks: set LLAMPC_SHARED to the folder holding tracks/ethz.csv")
            path = str(shared / "tracks" / f"{name}.csv")
        else:
            path = name
        for sc in args.scenarios.split(","):
            oracle = race(path, "oracle", sc, 0, 1, planner)
            limit = (LIMIT_LOW if sc == "grip-0.6" else LIMIT).get(name, np.nan)
            o = np.array(oracle["lap_times_s"])
            print(f"{name:10s} {sc:11s} {'oracle':17s} {np.round(o, 3)!s:24s} {o[1] / limit if len(o) > 1 else np.nan:10.4f}"
                  f" {'':20s} {oracle['violation_time_s']:7.2f} {int(oracle['violation_time_s'] > 0):5d}/1"
                  + _ends([oracle]), flush=True)
            for k in args.model_top_k:
                runs = [race(path, "lla", sc, seed, k, planner) for seed in range(args.seeds)]
                done = [np.array(r["lap_times_s"]) for r in runs if len(r["lap_times_s"]) == 3]
                laps = np.mean(done, axis=0) if done else np.full(3, np.nan)
                ratio = np.array([d / o for d in done]) if done and len(o) == 3 else np.full((1, 3), np.nan)
                off = [r["violation_time_s"] for r in runs]
                print(f"{name:10s} {sc:11s} {f'lla model_top_k={k}':17s} {np.round(laps, 3)!s:24s} {laps[1] / limit:10.4f}"
                      f" {ratio.min():8.4f}-{ratio.max():.4f}   {max(off):7.2f} {sum(v > 0 for v in off):5d}/{len(runs)}"
                      + _ends(runs), flush=True)
    return 0


def _ends(runs) -> str:
    """The runs that did not complete their laps, as ``  seed: end reason``."""
    bad = [f"{i}: {r['end_reason']}" for i, r in enumerate(runs) if r["end_reason"] != "laps_completed"]
    return f"  (did not finish: {', '.join(bad)})" if bad else ""


if __name__ == "__main__":
    raise SystemExit(main())
