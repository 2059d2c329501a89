"""Racing quality of the fast path against the reference path (prints figures).

Fast path: LLA-MPC with ``rti`` (one Gauss-Newton SQP step, HPIPM) and the compiled float32 bank
kernel (``c``). Reference path: the same controller with a converged NLP (``sqp`` or ``ipopt``)
and the float64 numpy bank. Same track, scenario, bank (same seed), 3 laps. Reports lap times,
the mu estimate over the race, and their relative differences (the issue asks <= 0.5 %).

    python benchmarks/bench_quality.py [--reference sqp|ipopt] [--bank-size 20000] [--laps 3]
        [--track T [T ...]] [--scenario paper-exp1 paper-exp2 ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from llampc.experiments.bench import default_track
from llampc.experiments.runner import RaceSettings, run_race


def race(track, scenario, n, laps, solver, backend, seed):
    s = RaceSettings(track=track, scenario=scenario, controller="lla", bank_size=n, laps=laps,
                     mpc_solver=solver, bank_backend=backend, seed=seed)
    t0 = time.perf_counter()
    r = run_race(s)
    return r, time.perf_counter() - t0


def compare(track, scenario, a) -> dict:
    """Fast and reference race of one (track, scenario) cell; prints and returns the comparison."""
    runs = {"fast (rti, c float32)": ("rti", "c"),
            f"reference ({a.reference}, numpy64)": (a.reference, "numpy64")}
    out = {}
    print(f"== {Path(track).stem if track else 'default'} / {scenario}")
    for name, (solver, backend) in runs.items():
        r, wall = race(track, scenario, a.bank_size, a.laps, solver, backend, a.seed)
        s, tr = r.summary, r.trace
        out[name] = {"lap_times_s": s["lap_times_s"], "end_reason": s["end_reason"],
                     "violation_time_s": s["violation_time_s"], "mu_est": tr["mu_est"],
                     "mu_true": tr["mu_true"], "t": tr["t"], "step_ms_median": s["step_time_ms"]["median"],
                     "solver_failures": s["solver_failures"], "wall_s": wall}
        print(f"{name:28s} laps {', '.join(f'{t:.3f}' for t in s['lap_times_s'])} s, off track "
              f"{s['violation_time_s']:.2f} s, end {s['end_reason']}, step median "
              f"{s['step_time_ms']['median']:.2f} ms, failures {s['solver_failures']}, wall {wall:.0f} s")
    fast, ref = out.values()
    lt_f, lt_r = np.array(fast["lap_times_s"]), np.array(ref["lap_times_s"])
    m = min(len(lt_f), len(lt_r))
    rel_lap = (lt_f[:m] - lt_r[:m]) / lt_r[:m]
    n = min(len(fast["mu_est"]), len(ref["mu_est"]))
    mf, mr = np.asarray(fast["mu_est"][:n], float), np.asarray(ref["mu_est"][:n], float)
    rel_mu = np.abs(mf - mr) / np.abs(mr)
    mu_true = np.asarray(ref["mu_true"][:n], float)
    summary = {
        "track": str(track), "scenario": scenario,
        "lap_time_rel_diff": rel_lap.tolist(),
        "total_time_rel_diff": float((lt_f[:m].sum() - lt_r[:m].sum()) / lt_r[:m].sum()) if m else None,
        "mu_rel_diff_mean": float(np.mean(rel_mu)), "mu_rel_diff_median": float(np.median(rel_mu)),
        "mu_rel_diff_p95": float(np.percentile(rel_mu, 95)),
        "mu_mean_rel_diff": float((mf.mean() - mr.mean()) / mr.mean()),
        "mu_abs_err_vs_true": {"fast": float(np.mean(np.abs(mf - mu_true))),
                               "reference": float(np.mean(np.abs(mr - mu_true)))},
    }
    print(f"lap time relative difference fast vs reference: "
          f"{', '.join(f'{100 * d:+.3f} %' for d in rel_lap)}; total {100 * (summary['total_time_rel_diff'] or np.nan):+.3f} %")
    print(f"mu estimate relative difference per step: mean {100 * summary['mu_rel_diff_mean']:.3f} %, median "
          f"{100 * summary['mu_rel_diff_median']:.3f} %, p95 {100 * summary['mu_rel_diff_p95']:.3f} %; "
          f"race-mean mu {100 * summary['mu_mean_rel_diff']:+.3f} %")
    print(f"mean |mu_est - mu_true|: fast {summary['mu_abs_err_vs_true']['fast']:.4f}, reference "
          f"{summary['mu_abs_err_vs_true']['reference']:.4f}")
    for v in out.values():
        for k in ("mu_est", "mu_true", "t"):
            v[k] = np.asarray(v[k], float).tolist()
    return {"runs": out, "summary": summary}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference", default="sqp", choices=["sqp", "ipopt"])
    ap.add_argument("--bank-size", type=int, default=20000)
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--track", nargs="+", default=None, help="one or more tracks (default: ETHZ)")
    ap.add_argument("--scenario", nargs="+", default=["paper-exp2"], help="one or more scenarios")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    tracks = [default_track()] if a.track is None else a.track
    cells = [compare(t, sc, a) for t in tracks for sc in a.scenario]
    print("\ncell                      laps fast vs reference                 total     race-mean mu  mu p95")
    for c in cells:
        sm = c["summary"]
        print(f"{Path(sm['track']).stem + ' / ' + sm['scenario']:25s} "
              f"{' '.join(f'{100 * d:+.3f}%' for d in sm['lap_time_rel_diff']):38s} "
              f"{100 * (sm['total_time_rel_diff'] or np.nan):+.3f}%  {100 * sm['mu_mean_rel_diff']:+.3f}%      "
              f"{100 * sm['mu_rel_diff_p95']:.2f}%")
    if a.json:
        a.json.write_text(json.dumps(cells if len(cells) > 1 else cells[0], indent=1))


if __name__ == "__main__":
    main()
