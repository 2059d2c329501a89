"""The adaptive RTI's NMPC step, before and after the one-builder split, replayed interleaved in one process.

    python benchmarks/steptime_nmpc.py [--steps 350] [--evict-mb 4] [--repeats 3]

Records the NMPC inputs of LLA-MPC's closed loop (ETHZ, paper-exp2, N = 20000, the bench's loop),
then replays them on two NMPCs, interleaved sample by sample: ``fused`` (the first QP from the
compiled ``qp_shift`` builder, the further ones from the compiled builder at any w, the objective of a
shortened step through CasADi's DM ``call``: the code before this change) and ``split`` (the default
now: the shifted warm start, then the one builder at any w for every step; the objective on
buffers). Before each solve ``--evict-mb`` of memory is read, as the look-back's bank pass does
between two solves in a race, so the caches are as cold as there. Prints the thread time of the
solves by Gauss-Newton steps per sample, median and p99, and checks that both give the same plans.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _record(steps: int):
    from llampc.experiments.bench import _make_loop, default_track, parse_config
    from llampc.experiments.runner import RaceSettings
    from llampc.planning import plan_track
    from llampc.tracks import load_track
    from steptime_profile import _advance, _one_step

    track = default_track()
    base = RaceSettings(track=track, scenario="paper-exp2", seed=0, max_time=1e3, laps=100)
    trk = load_track(track)
    raceline, library = plan_track(trk)
    lp = _make_loop(parse_config("lla-2e4"), base, {}, trk, raceline, library)
    rec, nm = [], lp.controller.nmpc
    solve = nm.solve

    def recording(*a):
        rec.append(tuple(np.copy(v) if isinstance(v, np.ndarray) else v for v in a))
        return solve(*a)

    nm.solve = recording
    for _ in range(steps):
        _one_step(lp)
        lp.controller.prepare_next()
        _advance(lp)
    return rec


def _fused(settings):
    """An NMPC taking the path of the code before the split (see the module docstring)."""
    from llampc.control.mpc import NMPC
    from llampc.jit import jit_compile

    nm = NMPC(settings)
    nm.wait_jit()
    g, status = jit_compile(nm._qp_shift, wait=True).load()
    if g is None:
        raise SystemExit(f"qp_shift did not compile: {status}")
    nm._qp_shift, nm._split = g, False
    nm._objective = lambda x, P: float(nm._f_J.call([x, P])[0])
    return nm


def main(argv=None):
    from llampc.control.mpc import NMPC, MPCSettings

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=350)
    ap.add_argument("--evict-mb", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    rec = _record(a.steps)
    big = np.ones(int(a.evict_mb * 1e6 / 8))
    for rep in range(a.repeats):
        nms = {"fused": _fused(MPCSettings()), "split": NMPC(MPCSettings())}
        nms["split"].wait_jit()
        t = {k: [] for k in nms}
        steps, plans = [], {k: [] for k in nms}
        rng = np.random.default_rng([rep, 5])
        for args in rec:
            for k in (list(nms) if rng.random() < 0.5 else list(nms)[::-1]):
                big.sum()
                t0 = time.thread_time()
                r = nms[k].solve(*args)
                t[k].append(time.thread_time() - t0)
                plans[k].append((r.u, r.cost))
            steps.append(r.iterations)
        same = all(np.array_equal(pa[0], pb[0]) and pa[1] == pb[1]
                   for pa, pb in zip(plans["fused"], plans["split"], strict=True))
        it = np.asarray(steps)
        for k, v in t.items():
            v = np.asarray(v) * 1e3
            by = ", ".join(f"{n} steps: {np.sum(it == n)} x {v[it == n].mean():.3f}" for n in np.unique(it))
            print(f"repeat {rep} {k:5s} median {np.median(v):.3f} p99 {np.percentile(v, 99):.3f} ms | mean by "
                  f"Gauss-Newton steps: {by} | same plans and costs: {same}")


if __name__ == "__main__":
    main()
