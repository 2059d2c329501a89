"""NMPC solve time: RTI variants, sqp, ipopt side by side on one closed-loop segment (prints figures).

Variants: ``rti`` (default: HPIPM primal warm start, JIT-compiled QP builder), ``rti-interp``
(the same, QP builder interpreted), ``rti-cold`` (HPIPM started cold), ``sqp`` (converged
Gauss-Newton SQP), ``ipopt`` (converged, exact Hessian). Besides the wall time of ``solve`` the
table has its process time and HPIPM's interior-point iterations per step. (The earlier 'stacked'
QP layout and the OSQP/qrqp/daqp QP solvers left the library: check out a commit before their
removal for those A/B runs.)

The solvers are stepped in lockstep on the same closed loop (the RTI loop drives the true
plant; sqp and ipopt solve the same state each step with their own warm starts), interleaved so
machine noise hits them alike. Also reports the tracking error of the RTI loop.

    python benchmarks/bench_mpc.py [--steps 400]     (--steps 40: a smoke run of a few seconds)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from llampc.control import NMPC, Boundary, MPCSettings, PredictionModel
from llampc.vehicle import ORCA, ORCA_LIMITS, get_model, rk4


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=400)
    args = ap.parse_args(argv)
    H, Ts = 20, 0.02
    variants = {"rti": {}, "rti-interp": {"jit": False}, "rti-cold": {"hpipm_warm_start": False},
                "sqp": {"solver": "sqp"}, "ipopt": {"solver": "ipopt"}}
    solvers = {}
    for name, kw in variants.items():
        t0 = time.perf_counter()
        solvers[name] = NMPC(MPCSettings(**{"solver": "rti", **kw}), PredictionModel.from_structure("dynamic"),
                             ORCA_LIMITS)
        print(f"build {name:10s} {time.perf_counter() - t0:6.2f} s")
    # a figure-eight-like reference: circle R = 0.8 m at 2 m/s with a 20 %-grip-loss plant
    R, v = 0.8, 2.0
    theta_plant = ORCA.scaled(Df=0.8, Dr=0.8).theta
    dyn = get_model("dynamic").numpy
    x, u = np.array([R, 0.0, np.pi / 2, v, 0.0, 0.0]), np.zeros(2)
    times = {k: [] for k in solvers}
    cpu = {k: [] for k in solvers}
    iters = {k: [] for k in solvers}
    qp_iters = {k: [] for k in solvers}
    du0 = []
    dev = []
    for t in range(args.steps):
        ph = v / R * Ts * (t + np.arange(1, H + 1))
        c = np.column_stack([R * np.cos(ph), R * np.sin(ph)])
        bnd = Boundary(c, -c / R, -0.1 * np.ones(H), 0.1 * np.ones(H))
        ref = c
        order = list(solvers)
        np.random.default_rng(t).shuffle(order)
        res = {}
        for name in order:
            c0 = time.process_time()
            r = solvers[name].solve(x, u, ref, bnd, ORCA.theta)
            cpu[name].append(time.process_time() - c0)
            res[name] = r
            times[name].append(r.solve_time_s)
            iters[name].append(r.iterations)
            if name.startswith("rti"):
                qp_iters[name].append(solvers[name].qp_iterations)
        du0.append(np.abs(res["rti"].u[0] - res["ipopt"].u[0]))
        u = res["rti"].u[0]
        x = rk4(dyn, x, u, theta_plant, ORCA.fixed, Ts, 10)
        dev.append(abs(np.hypot(x[0], x[1]) - R))
    skip = min(20, args.steps // 2)
    print(f"\n{args.steps} steps (first {skip} skipped), H = {H}, Ts = {Ts}")
    print(f"{'solver':10s} {'median ms':>10s} {'p99 ms':>8s} {'cpu med':>8s} {'/rti':>6s} {'SQP it':>7s} "
          f"{'QP it':>6s} {'failures':>9s}")
    med = {}
    for name in solvers:
        med[name] = np.median(np.array(cpu[name][skip:]) * 1e3)
    for name in solvers:
        a = np.array(times[name][skip:]) * 1e3
        qi = np.mean(qp_iters[name][skip:]) if qp_iters[name] else float("nan")
        print(f"{name:10s} {np.median(a):10.3f} {np.percentile(a, 99):8.3f} {med[name]:8.3f} "
              f"{med[name] / med['rti']:6.2f} {np.mean(iters[name][skip:]):7.2f} {qi:6.1f} {solvers[name].failures:9d}")
    print("(/rti: ratio of the median process times)")
    du0 = np.array(du0[skip:])
    print(f"|u0_rti - u0_ipopt| max: d {du0[:, 0].max():.2e}, delta {du0[:, 1].max():.2e} rad")
    print(f"RTI loop on the 0.8-grip plant: radial deviation mean {1e3 * np.mean(dev[skip:]):.2f} mm, "
          f"max {1e3 * np.max(dev[skip:]):.2f} mm")


if __name__ == "__main__":
    main()
