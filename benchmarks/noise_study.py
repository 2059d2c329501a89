"""How LLA-MPC degrades with sensor noise on the observed state, and what makes the look-back robust.

Races ``lla`` (bank N = 20000, ``sudden`` scenario, 2 laps) with seeded Gaussian noise on the
*observed* state (the plant is exact) at multiples of a realistic level

    REALISTIC = [1 cm, 1 cm, 1 deg, 0.05 m/s, 0.05 m/s, 0.1 rad/s]   (x, y, psi, vx, vy, omega)

and prints, per variant of the look-back and noise level (mean over the seeds): race time of the
laps completed, off-track (violation) time, mean |mu_est - mu_true|, mean |deviation| from the race
line, laps completed. Variants: ``W`` (look-back window [steps]) and ``K`` (``mu_top_k``: the
friction estimate is the mean mu of the K best models of the window).

Usage::

    python benchmarks/noise_study.py                      # the full study (2 processes)
    python benchmarks/noise_study.py --levels 0 1 --variants W10K1 W10K50 --seeds 0 --jobs 2
    python benchmarks/noise_study.py --json results.json  # also write every race's numbers
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

REALISTIC = (0.01, 0.01, math.radians(1.0), 0.05, 0.05, 0.1)


def parse_variant(text: str) -> dict:
    m = re.fullmatch(r"W(\d+)K(\d+)", text)
    if not m:
        raise SystemExit(f"variant {text!r}: expected WxKy, e.g. W10K1")
    return {"window": int(m.group(1)), "mu_top_k": int(m.group(2))}


def one_race(job):
    from llampc.experiments.runner import RaceSettings, run_race

    variant, level, seed, args = job
    noise = None if level == 0 else [level * s for s in REALISTIC]
    settings = RaceSettings(track=args["track"], controller="lla", scenario=args["scenario"], laps=args["laps"],
                            bank_size=args["bank_size"], seed=seed, state_noise=noise, **parse_variant(variant))
    t0 = time.perf_counter()
    s = run_race(settings).summary
    lap_times = s["lap_times_s"]
    return {
        "variant": variant, "level": level, "seed": seed,
        "laps_completed": s["laps_completed"], "race_time_s": float(sum(lap_times)) if lap_times else None,
        "lap_times_s": lap_times, "violation_time_s": s["violation_time_s"],
        "mu_abs_error_mean": s["mu_abs_error_mean"], "mean_deviation_m": s["mean_deviation_m"],
        "end_reason": s["end_reason"], "wall_s": time.perf_counter() - t0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--track", default="", help="track ('' = the default built-in track)")
    ap.add_argument("--scenario", default="sudden")
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--bank-size", type=int, default=20000)
    ap.add_argument("--levels", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0],
                    help="noise levels, multiples of REALISTIC")
    ap.add_argument("--variants", nargs="+", default=["W10K1", "W10K50", "W25K1", "W25K50"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", help="write every race's numbers to this file")
    a = ap.parse_args()
    args = {"track": a.track, "scenario": a.scenario, "laps": a.laps, "bank_size": a.bank_size}
    jobs = [(v, lv, sd, args) for v in a.variants for lv in a.levels for sd in a.seeds]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.jobs) as ex:
        rows = list(ex.map(one_race, jobs))
    print(f"# {len(rows)} races in {time.perf_counter() - t0:.0f} s; track {a.track or 'default'}, "
          f"{a.scenario}, {a.laps} laps, N = {a.bank_size}, seeds {a.seeds}; noise = level x "
          f"[{', '.join(f'{v:.4g}' for v in REALISTIC)}]")
    print(f"{'variant':8s} {'level':>5s} {'race [s]':>9s} {'off [s]':>8s} {'mu err':>7s} {'dev [m]':>8s} "
          f"{'laps':>5s}  end")

    def mean(vals):
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else float("nan")

    for v in a.variants:
        for lv in a.levels:
            rs = [r for r in rows if r["variant"] == v and r["level"] == lv]
            full = [r for r in rs if r["laps_completed"] == a.laps]
            print(f"{v:8s} {lv:5.2f} {mean([r['race_time_s'] for r in full]):9.3f} "
                  f"{mean([r['violation_time_s'] for r in rs]):8.3f} {mean([r['mu_abs_error_mean'] for r in rs]):7.4f} "
                  f"{mean([r['mean_deviation_m'] for r in rs]):8.4f} {mean([r['laps_completed'] for r in rs]):5.2f}  "
                  f"{','.join(sorted({r['end_reason'] for r in rs}))}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
