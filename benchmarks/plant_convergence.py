"""Convergence check of the commonroad-mb plant's integrator: RK4 and explicit Euler with 1-40 substeps
per 20 ms period against RK4 with 80 substeps, over a 4 s manoeuvre at 20 m/s (steering sine of
0.02 rad, about 4 m/s^2 lateral, 2 s of drive, then 2 s of braking at 4 m/s^2). Prints the final error of [x, y, psi, vx, vy, omega]
and the cost per period. Usage: ``python benchmarks/plant_convergence.py``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from llampc.simulation.commonroad import MBModel

DT = 0.02


def run(model, method, n, T=4.0):
    x = model.initial([0, 0, 0, 20.0, 0, 0])
    for k in range(int(T / DT)):
        t = k * DT
        u = [0.04 * math.cos(2 * t), 3.0 if t < 2 else -4.0]
        if method == "rk4":
            x = model.step(x, u, DT, n)
        else:
            for _ in range(n):
                x = x + (DT / n) * model.f(x, u)
    return x[[0, 1, 4, 3, 10, 5]]


def main():
    model = MBModel(2)
    ref = run(model, "rk4", 80)
    for method in ("rk4", "euler"):
        for n in (1, 2, 4, 8, 16, 40):
            t0 = time.perf_counter()
            with np.errstate(all="ignore"):
                x = run(model, method, n)
            ms = (time.perf_counter() - t0) / 200 * 1e3
            print(f"{method:5s} {n:3d} substeps: {ms:6.2f} ms/period, |error| {np.array2string(np.abs(x - ref), precision=4)}")


if __name__ == "__main__":
    main()
