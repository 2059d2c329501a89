"""Per-step cost of the plant (llampc.simulation.Simulator), backends and substeps side by side.

Run: ``python benchmarks/simulation_plant_step.py [--track PATH] [--steps N]``. Prints the median
of 5 interleaved repetitions per configuration and ratios to the default (casadi, 10 substeps),
so the numbers are comparable on a noisy shared machine.
"""

import argparse
import time

import numpy as np

from llampc.simulation import Simulator, scenario_from_name, start_state


def drive(sim, x0, us):
    sim.reset(x0)
    t0 = time.perf_counter()
    for u in us:
        sim.step(u)
    return (time.perf_counter() - t0) / len(us)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--track", default="../shared/tracks/ethz.csv")
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args()
    from llampc.tracks.io import load_track

    track = load_track(args.track)
    rng = np.random.default_rng(0)
    us = np.column_stack([rng.uniform(0.1, 0.3, args.steps), rng.uniform(-0.05, 0.05, args.steps)])
    configs = [("casadi", 10, track), ("casadi", 5, track), ("numpy", 10, track), ("casadi", 10, None),
               ("numpy", 10, None)]
    sims = {c: Simulator(track=c[2], schedule=scenario_from_name("gradual"), backend=c[0], substeps=c[1])
            for c in configs}
    x0 = start_state(track, 0.5)
    times = {c: [] for c in configs}
    for _ in range(5):
        for c in configs:
            times[c].append(drive(sims[c], x0, us))
    base = np.median(times[configs[0]])
    print(f"{'backend':8s} {'substeps':>8s} {'track':>6s} {'us/step':>9s} {'ratio':>6s} {'1500 steps':>10s}")
    for c in configs:
        m = np.median(times[c])
        print(f"{c[0]:8s} {c[1]:8d} {'yes' if c[2] is not None else 'no':>6s} {m * 1e6:9.1f} {m / base:6.2f} "
              f"{m * 1500:9.2f}s")


if __name__ == "__main__":
    main()
