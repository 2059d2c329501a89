"""The per-mu gate of issue 14 (benchmarks/README.md, "Per-mu paths at low grip, part 4"): races of
one [planner] configuration on the gate's cells, one at a time, one JSON line per race.

    python benchmarks/permu_gate.py --cfg F --cells ethz:grip-0.6:oracle:0 ethz:grip-0.6:lla:0-2 \
        --out results.jsonl [--tables '{"lookback": {"mu_mean": "geometric"}}']

A cell is ``track:scenario:controller:seeds`` (seeds ``a-b`` or ``a``); the track is a built-in name or
one of the paper's (ethz, ethzmobil, read from the shared folder); ``grip-0.6`` is constant Df, Dr x 0.6
as in ``mintime_grid.py``; ``default`` is the track's default scenario. ``--tables``: further tables of
the races (e.g. ``[lookback]``). Each row also has the friction estimate's mean error and mean absolute
error from 2 s on (``mu_bias``, ``mu_abs_err``; LLA-MPC) and, after a friction change, the mean absolute
error from 0.5 s after its end on (``mu_abs_err_drop``, the drop response; :func:`change_end`).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from llampc.experiments.metrics import change_end
from llampc.experiments.runner import RaceSettings, run_race
from llampc.tracks import shared_dir

PER_MU = {"path": "per-mu", "mu_factors": [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4], "lateral_speed_ratio": 1.1,
          "path_start_hold": 1.0}
CONFIGS = {
    "default": {},
    "E": {**PER_MU, "allowance": 0.01},
    "F": {**PER_MU, "allowance": 0.02, "allowance_low": 0.01},
    "H": {**PER_MU, "allowance": 0.02, "allowance_low": 0.01, "steer_margin": 0.05},
    "I": {**PER_MU, "allowance": 0.02, "allowance_low": 0.01, "steer_margin": 0.025},
    "J": {**PER_MU, "allowance": 0.02, "allowance_low": 0.01, "steer_margin": 0.025, "lateral_speed_ratio": 1.2},
}
"""The candidates of benchmarks/README.md "Per-mu paths at low grip, part 3" (E, F), the defaults, and
part 4's: H (F with a 5 % steering reserve, ``steer_margin``), I (2.5 %) and J (I with
``lateral_speed_ratio`` 1.2)."""
LOW_GRIP = {"kind": "sudden", "onset": "t>=0", "factor": 0.6, "duration": 0.03, "name": "grip-0.6"}
"""Constant Df, Dr x 0.6 from the second step on (as ``mintime_grid.LOW_GRIP``)."""


def race(track: str, scenario: str, controller: str, seed: int, planner: dict, extra: dict | None = None,
         fields: dict | None = None, trace_to: str | None = None) -> dict:
    """One 3-lap race; its summary with the wall time and the friction estimate's error. ``fields``:
    further :class:`RaceSettings` fields (e.g. ``gamma``); ``trace_to``: save the trace there (``.npz``)."""
    path = str(shared_dir() / "tracks" / f"{track}.csv") if track in ("ethz", "ethzmobil") else track
    kw = {} if scenario == "default" else {"scenario": "constant" if scenario == "grip-0.6" else scenario}
    s = RaceSettings(track=path, controller=controller, laps=3, seed=seed, **kw, **(fields or {}))
    tables = {**(extra or {}), "planner": dict(planner)}
    if scenario == "grip-0.6":
        tables["scenario"] = LOW_GRIP
    t0 = time.perf_counter()
    result = run_race(s, tables)
    summary, tr = result.summary, result.trace
    if trace_to:
        np.savez_compressed(trace_to, **{k: np.asarray(v) for k, v in tr.items()})
    t, mu_true = np.asarray(tr["t"]), np.asarray(tr["mu_true"])
    late = t >= 2.0
    err = (np.asarray(tr["mu_est"]) - mu_true)[late]
    end = change_end(t, mu_true) if t.size > 1 else None
    after = (t >= end + 0.5)[late] if end is not None and end > 0.1 else None  # not grip-0.6's step at t = 0
    return {"wall_s": time.perf_counter() - t0, **{k: summary[k] for k in
            ("lap_times_s", "violation_time_s", "end_reason", "scenario")},
            "mu_bias": float(err.mean()) if err.size else None,
            "mu_abs_err": float(np.abs(err).mean()) if err.size else None,
            "mu_abs_err_drop": float(np.abs(err[after]).mean()) if after is not None and after.any() else None}


def _seeds(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cfg", default="default", help="one of " + ", ".join(CONFIGS) + " or a JSON [planner] table")
    ap.add_argument("--cells", nargs="+", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--tables", default="{}", help="JSON: further tables of every race (not [planner])")
    ap.add_argument("--settings", default="{}", help="JSON: further RaceSettings fields (e.g. gamma, model_top_k)")
    ap.add_argument("--traces", default="", help="folder: save each race's trace there as an .npz")
    args = ap.parse_args(argv)
    planner = CONFIGS[args.cfg] if args.cfg in CONFIGS else json.loads(args.cfg)
    extra = json.loads(args.tables)
    fields = json.loads(args.settings)
    for cell in args.cells:
        track, scenario, controller, seeds = cell.split(":")
        for seed in _seeds(seeds):
            trace_to = (f"{args.traces}/{track}-{scenario}-{controller}-s{seed}.npz" if args.traces else None)
            row = {"cfg": args.cfg, "tables": extra, "settings": fields, "track": track, "scenario": scenario,
                   "controller": controller, "seed": seed,
                   **race(track, scenario, controller, seed, planner, extra, fields, trace_to)}
            print(json.dumps(row), flush=True)
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
