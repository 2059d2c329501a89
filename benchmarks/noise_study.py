"""How LLA-MPC degrades with sensor noise on the observed state, and what makes the look-back robust.

Races ``lla`` (bank N = 20000, ``sudden`` scenario, 2 laps) with seeded Gaussian noise on the
*observed* state (the plant is exact) at multiples of a realistic level

    REALISTIC = [1 cm, 1 cm, 1 deg, 0.05 m/s, 0.05 m/s, 0.1 rad/s]   (x, y, psi, vx, vy, omega)

and prints, per variant of the look-back and noise level (mean over the seeds): race time of the
laps completed, off-track (violation) time, mean |mu_est - mu_true|, mean |deviation| from the race
line, laps completed. Variants: ``W`` (look-back window [steps]) and ``K`` (``mu_top_k``: the
friction estimate is the mean mu of the K best models of the window).

Results (default track ``switchback``, ``sudden``, 2 laps, N = 20000, commit b460b1e + this change;
mean over seeds 0-2 (levels 0.5, 2) or 0-4 (levels 0, 1); race = both laps [s], off = off-track time):

    variant  level  race [s]  off [s]  mu err  dev [m]  laps
    W10K1     0.00    11.848    0.000  0.0237   0.0082  2.00   (paper: K = 1)
    W10K1     0.50    12.079    0.000  0.0348   0.0158  2.00
    W10K1     1.00    12.248    0.048  0.0519   0.0264  2.00
    W10K1     2.00    12.685    0.160  0.0943   0.0519  1.67   (1 of 3 seeds spun)
    W10K100   0.00    11.836    0.000  0.0127   0.0075  2.00   (new default mu_top_k = 100)
    W10K100   0.50    12.050    0.000  0.0288   0.0144  2.00
    W10K100   1.00    12.233    0.028  0.0423   0.0233  2.00
    W10K100   2.00    12.619    0.320  0.0776   0.0401  1.67   (1 of 3 seeds spun)
    W10K300   0.00    11.832    0.000  0.0132   0.0074  2.00
    W10K300   1.00    12.243    0.016  0.0408   0.0259  2.00
    W15K100   0.00    11.835    0.000  0.0127   0.0074  2.00
    W15K100   1.00    12.232    0.008  0.0385   0.0269  2.00

Averaging the mu of the 100 best models halves the mu error without noise and cuts it by ~20 %
with noise, at equal lap times; a longer window (W = 25, an earlier run of this script on older
code) adapts too slowly to the sudden drop (cars spun or got stuck at every level), W = 15 is within
the seed spread of W = 10. Realistic noise (1x) costs ~0.4 s over two laps (+3 %) and ~0.03 s off
track.

The results above are without the state estimator (``--estimator off``, the default here);
benchmarks/noise_robustness.py measures it on the paper's grid.

Usage::

    python benchmarks/noise_study.py --estimator auto     # with the state estimator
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
    mode = args["estimator"] if noise is not None else "off"  # nothing to filter without noise
    s = run_race(settings, {"estimator": {"mode": mode}}).summary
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
    ap.add_argument("--estimator", choices=("auto", "on", "off"), default="off",
                    help="[estimator] mode (off: the raw observations, as in the results above)")
    ap.add_argument("--json", help="write every race's numbers to this file")
    a = ap.parse_args()
    args = {"track": a.track, "scenario": a.scenario, "laps": a.laps, "bank_size": a.bank_size,
            "estimator": a.estimator}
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
