"""Observation noise on the paper's grid: the Oracle and LLA-MPC with and without the state estimator.

For every track (ETHZ, ETHZMobil) and scenario (paper-exp1/2/3) it races

* ``oracle clean``: the Oracle without noise (the reference; seed-independent), ``lla clean``:
  LLA-MPC without noise (its bank depends on the seed),
* ``oracle raw`` / ``lla raw``: seeded Gaussian noise on the observed state, no estimator
  (``[estimator] mode = "off"``),
* ``oracle ekf`` / ``lla ekf``: the same noise (same seeds: the same noise draws) through the
  state estimator (``[estimator] mode = "on"``, :mod:`llampc.control.estimation`),

and prints per cell and variant the race time (all laps) and its excess over the clean Oracle, the
excess of LLA over the Oracle under the same noise and estimator, and the off-track time (mean and
max over the seeds). ``--defaults``: ``package`` races with the package defaults; ``new`` sets
``model_top_k = 100`` and ``[planner] reference = "min-time"``; ``today`` sets the defaults before
they changed to those (``model_top_k = 1``, ``gamma = 0.3``, the min-curvature reference).

Noise levels (``--level``; std of [x, y, psi, vx, vy, omega]):

* ``legacy``: [1 cm, 1 cm, 1 deg, 0.05 m/s, 0.05 m/s, 0.1 rad/s] (benchmarks/noise_study.py);
* ``orca``: [2 mm, 2 mm, 1 deg, 0.05 m/s, 0.05 m/s, 0.02 rad/s] (ORCA's camera tracking and an
  onboard gyro: see benchmarks/README.md, "Observation noise and the state estimator").

Usage::

    python benchmarks/noise_robustness.py --level orca --seeds 0 1 2 --jobs 2 --variants "oracle clean" "oracle ekf" \
        "lla ekf" [--prior paper]
        # today's noisy defaults, no tables (benchmarks/README.md, "The local correction compiled, and the
        # filtered Oracle's floor on ETHZ exp. 3": per-mu paths, drop_release, the residual test, peak_hold;
        # "The prior-paper peak test confirmed by the fit's residual": peak_confirm)
    python benchmarks/noise_robustness.py --level orca --seeds 0 1 2 --variants "lla ekf" --prior paper \
        --tables '{"refine": {"peak_confirm": false}}'     # the fit's peak test without the confirmation
    python benchmarks/noise_robustness.py --seeds 0 1                     # the full table
    python benchmarks/noise_robustness.py --tracks ethz --scenarios paper-exp2 --seeds 0 --defaults today
    python benchmarks/noise_robustness.py --json rows.json --jobs 2
    python benchmarks/noise_robustness.py --level orca --drop off --variants "lla ekf"   # without the detector
    python benchmarks/noise_robustness.py --level orca --prior paper --tables '{"estimator": {"fall_window": 10}}'
    python benchmarks/noise_robustness.py --level orca --variants "lla ekf" --tables '{"lookback": {"drop_noise_samples": 0}}'
        # without the drop tests under noise (issue 15: the look-back's CUSUM test, the fit's peak test)
    python benchmarks/noise_robustness.py --level orca --variants "oracle clean" "oracle ekf" "lla ekf" \
        --tables '{"mpc": {"rear_slip_max": 0.75}}'
        # the NMPC's soft rear-slip bound in the noisy races (benchmarks/README.md, "The flick of ETHZMobil
        # under noise")
    python benchmarks/noise_robustness.py --level orca --tracks ethzmobil --variants "oracle clean" "oracle ekf" \
        "lla ekf" --tables '{"estimator": {"rear_slip_from_stage": 1}}'
        # ETHZMobil only, the bound on every predicted stage (before the default 12: benchmarks/README.md,
        # "Measurement noise on ETHZMobil: a bound on the plan's end")
    python benchmarks/noise_robustness.py --level orca --seeds 0 1 2 --variants "oracle clean" "oracle ekf" \
        "lla ekf" --tables '{"estimator": {"path": "per-mu", "max_slip": 0.45, "path_hysteresis": 0.2}}'
        # the per-mu paths in the noisy races, planned with a body-slip bound (benchmarks/README.md,
        # "The per-mu paths under noise")
    python benchmarks/noise_robustness.py --level orca --seeds 0 1 2 --variants "oracle ekf" "lla ekf" --prior paper \
        --tables '{"estimator": {"path": "per-mu", "max_slip": 0.45, "path_hysteresis": 0.2, "path_scaled_speeds": true}}'
        # on those paths, speeds feasible on the path driven (benchmarks/README.md, "LLA-MPC on the per-mu
        # paths under noise"; also path_window, model_detection)
"""

from __future__ import annotations

import argparse
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

LEVELS = {
    "legacy": (0.01, 0.01, math.radians(1.0), 0.05, 0.05, 0.1),
    "orca": (0.002, 0.002, math.radians(1.0), 0.05, 0.05, 0.02),
}
TRACKS = {"ethz": "/work/shared/tracks/ethz.csv", "ethzmobil": "/work/shared/tracks/ethzmobil.csv"}
VARIANTS = ("oracle clean", "lla clean", "oracle raw", "lla raw", "oracle ekf", "lla ekf")


def tables_for(defaults: str, variant: str, drop: str = "on", prior: str = "default",
               extra: dict | None = None) -> tuple[dict, dict]:
    """(RaceSettings overrides, tables) of a variant under ``defaults`` (see ``--defaults``); ``drop =
    "off"`` turns LLA-MPC's friction-drop detector off (``[lookback] drop_samples = 0``); ``prior =
    "paper"``: LLA-MPC's bank on the paper's prior with bank refinement (``--prior``); ``extra``:
    tables merged into every noisy variant's (``--tables``)."""
    top, tables = {}, {}
    if prior == "paper" and variant.startswith("lla"):
        tables["bank"] = {"prior": "paper"}
        tables["refine"] = {"enabled": True}
    if drop == "off" and variant.startswith("lla"):
        tables["lookback"] = {"drop_samples": 0}
    if defaults == "new":
        top["model_top_k"] = 100
        tables["planner"] = {"reference": "min-time"}
    elif defaults == "today":
        top.update(model_top_k=1, gamma=0.3)
        tables["planner"] = {"reference": "min-curvature"}
    if not variant.endswith("clean"):
        tables["estimator"] = {"mode": "on" if variant.endswith("ekf") else "off"}
        for name, table in (extra or {}).items():
            tables[name] = {**tables.get(name, {}), **table}
    return top, tables


def one_race(job):
    from llampc.experiments.runner import RaceSettings, run_race

    track, scenario, variant, seed, a = job
    top, tables = tables_for(a["defaults"], variant, a.get("drop", "on"), a.get("prior", "default"),
                             a.get("tables"))
    noise = None if variant.endswith("clean") else list(LEVELS[a["level"]])
    settings = RaceSettings(track=TRACKS.get(track, track), controller=variant.split()[0], scenario=scenario,
                            laps=a["laps"], bank_size=a["bank_size"], seed=seed, state_noise=noise, **top)
    t0 = time.perf_counter()
    s = run_race(settings, tables).summary
    return {"track": track, "scenario": scenario, "variant": variant, "seed": seed,
            "laps_completed": s["laps_completed"], "lap_times_s": s["lap_times_s"],
            "race_time_s": s["race_time_s"] if s["laps_completed"] == a["laps"] else None,
            "violation_time_s": s["violation_time_s"], "mu_abs_error_mean": s["mu_abs_error_mean"],
            "end_reason": s["end_reason"], "wall_s": time.perf_counter() - t0}


def _mean(vals):
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else float("nan")


def print_table(rows, a) -> None:
    print(f"# noise level {a.level} = [{', '.join(f'{v:.4g}' for v in LEVELS[a.level])}], defaults {a.defaults}, "
          f"drop detector {getattr(a, 'drop', 'on')}, prior {getattr(a, 'prior', 'default')}, "
          f"tables {json.dumps(getattr(a, 'tables', {}))}, "
          f"N = {a.bank_size}, {a.laps} laps, seeds {a.seeds}")
    print("# race = all laps [s] (mean over seeds); vs clean = excess over the noise-free Oracle; "
          "vs oracle = LLA over the Oracle with the same noise and estimator; off = off-track time mean/max [s]")
    print(f"{'track':10s} {'scenario':10s} {'variant':13s} {'race [s]':>9s} {'vs clean':>9s} {'vs oracle':>9s} "
          f"{'off mean':>8s} {'off max':>8s}  laps")
    for track in a.tracks:
        for sc in a.scenarios:
            cell = [r for r in rows if r["track"] == track and r["scenario"] == sc]
            clean = _mean([r["race_time_s"] for r in cell if r["variant"] == "oracle clean"])
            for v in VARIANTS:
                rs = [r for r in cell if r["variant"] == v]
                if not rs:
                    continue
                race = _mean([r["race_time_s"] for r in rs])
                oracle = _mean([r["race_time_s"] for r in cell if r["variant"] == v.replace("lla", "oracle")])
                if v == "lla clean":
                    oracle = clean
                vs_o = f"{100 * (race / oracle - 1):+8.2f}%" if v.startswith("lla") else f"{'':9s}"
                off = [r["violation_time_s"] for r in rs]
                laps = ",".join(str(r["laps_completed"]) for r in rs)
                print(f"{track:10s} {sc:10s} {v:13s} {race:9.3f} {100 * (race / clean - 1):+8.2f}% {vs_o} "
                      f"{np.mean(off):8.3f} {np.max(off):8.3f}  {laps}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", nargs="+", default=list(TRACKS), help="track names of TRACKS or CSV paths")
    ap.add_argument("--scenarios", nargs="+", default=["paper-exp1", "paper-exp2", "paper-exp3"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--level", choices=sorted(LEVELS), default="legacy")
    ap.add_argument("--defaults", choices=("package", "today", "new"), default="package")
    ap.add_argument("--drop", choices=("on", "off"), default="on",
                    help="LLA-MPC's friction-drop detector (off: [lookback] drop_samples = 0, as before it existed)")
    ap.add_argument("--prior", choices=("default", "paper"), default="default",
                    help="LLA-MPC's bank prior: default, or paper ([bank] prior = 'paper' with [refine] enabled)")
    ap.add_argument("--tables", type=json.loads, default={}, metavar="JSON",
                    help='settings tables merged into every noisy variant\'s, e.g. \'{"estimator": {"adapt_steps": 5}}\'')
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--bank-size", type=int, default=20000)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", help="write every race's numbers to this file")
    ap.add_argument("--from-json", nargs="+", metavar="FILE", help="print the table of earlier --json files "
                    "(merged) instead of racing")
    a = ap.parse_args()
    if a.from_json:
        rows = [r for f in a.from_json for r in json.load(open(f))]
        a.seeds = sorted({r["seed"] for r in rows if r["variant"] != "oracle clean"})
        print_table(rows, a)
        return
    args = {"defaults": a.defaults, "level": a.level, "laps": a.laps, "bank_size": a.bank_size, "drop": a.drop,
            "prior": a.prior, "tables": a.tables}
    jobs = [(t, sc, v, sd, args) for t in a.tracks for sc in a.scenarios for v in a.variants
            for sd in (a.seeds[:1] if v == "oracle clean" else a.seeds)]
    t0 = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(a.jobs) as ex:
        for r in ex.map(one_race, jobs):
            rows.append(r)
            print(f"# {r['track']} {r['scenario']} {r['variant']} seed {r['seed']}: laps {r['lap_times_s']}, "
                  f"off {r['violation_time_s']:.2f} s, mu err {r['mu_abs_error_mean']}, {r['end_reason']}, "
                  f"{r['wall_s']:.0f} s", flush=True)
    print(f"# {len(rows)} races in {time.perf_counter() - t0:.0f} s")
    print_table(rows, a)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
