"""Where a LLA-MPC step's time goes: per-phase *thread* times (immune to other processes' load) of the
closed loop ``llampc bench`` runs, plus an optional cProfile of the timed steps.

    python benchmarks/steptime_profile.py --configs lla-2e4 oracle --steps 300 [--cprofile 30]

Per configuration: median / p99 / max of the step's thread time (the main thread's CPU time, so
time the process spends waiting for the CPU under load does not count), the same for the
preparation phase, and the median thread time of each phase (``bank``, ``window``, ``planner``,
``mpc``), measured by wrapping the controller's phase calls. The bank kernel's OpenMP threads (used
by the preparation phase at N >= its parallel threshold) are not in the main thread's time: for
the preparation phase at large N the wall time is printed too.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

import numpy as np


def _pct(a, q):
    return float(np.percentile(np.asarray(a) * 1e3, q)) if len(a) else float("nan")


class _PhaseClock:
    """Wrap methods so that their main-thread CPU time accumulates into ``self.acc[name]``."""

    def __init__(self):
        self.acc = {}
        self.gn_steps = 0  # Gauss-Newton steps of the last NMPC solve

    def wrap(self, obj, attr, name):
        f = getattr(obj, attr)

        def wrapped(*a, **k):
            t0 = time.thread_time()
            try:
                out = f(*a, **k)
                if name == "mpc":
                    self.gn_steps = int(out.iterations)
                return out
            finally:
                self.acc[name] = self.acc.get(name, 0.0) + time.thread_time() - t0

        setattr(obj, attr, wrapped)


def _instrument(loop):
    clock = _PhaseClock()
    c = loop.controller
    if hasattr(c, "lookback"):
        clock.wrap(c.lookback, "update", "lookback.update")
        clock.wrap(c.estimator, "update_from", "estimator")
        if c.drop is not None:
            clock.wrap(c.drop, "update", "drop")
        clock.wrap(c.lookback, "mean_model", "mean_model")
    clock.wrap(c.planner, "reference", "planner")
    clock.wrap(c.nmpc, "solve", "mpc")
    return clock


def main(argv=None):
    from llampc.experiments.bench import _make_loop, default_track, parse_config
    from llampc.experiments.runner import RaceSettings
    from llampc.planning import plan_track
    from llampc.tracks import load_track

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["lla-2e4", "oracle"])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--scenario", default="paper-exp2")
    ap.add_argument("--cprofile", type=int, default=0, help="print the top-N functions of a cProfile of the "
                    "first configuration's timed steps (0: no profile)")
    a = ap.parse_args(argv)
    track = default_track()
    base = RaceSettings(track=track, scenario=a.scenario, seed=0, max_time=1e3, laps=100)
    trk = load_track(track)
    raceline, library = plan_track(trk)
    loops = [_make_loop(parse_config(c), base, {}, trk, raceline, library) for c in a.configs]
    clocks = [_instrument(lp) for lp in loops]
    rec = [{"step": [], "prep": [], "prep_wall": [], "iters": [], "ph": {}} for _ in loops]
    prof = cProfile.Profile() if a.cprofile else None
    rng = np.random.default_rng([0, 11])
    for k in range(a.warmup + a.steps):
        for i in rng.permutation(len(loops)):
            lp, ck, r = loops[i], clocks[i], rec[i]
            ck.acc.clear()
            on = prof is not None and i == 0 and k >= a.warmup
            if on:
                prof.enable()
            t0 = time.thread_time()
            _one_step(lp)
            t1, w1 = time.thread_time(), time.perf_counter()
            lp.controller.prepare_next()
            t2, w2 = time.thread_time(), time.perf_counter()
            if on:
                prof.disable()
            if k >= a.warmup:
                r["step"].append(t1 - t0)
                r["prep"].append(t2 - t1)
                r["prep_wall"].append(w2 - w1)
                r["iters"].append(ck.gn_steps)
                for n, v in ck.acc.items():
                    r["ph"].setdefault(n, []).append(v)
            _advance(lp)
    for lp, r in zip(loops, rec, strict=True):
        ph = " ".join(f"{n} {_pct(v, 50):.3f}/{_pct(v, 99):.3f}" for n, v in r["ph"].items())
        tot = np.add(r["step"], r["prep"])
        print(f"{lp.cfg.name:28s} step med {_pct(r['step'], 50):.3f} p99 {_pct(r['step'], 99):.3f} "
              f"max {_pct(r['step'], 100):.3f} | prep med {_pct(r['prep'], 50):.3f} p99 {_pct(r['prep'], 99):.3f} "
              f"(wall med {_pct(r['prep_wall'], 50):.3f}) | step+prep p99 {_pct(tot, 99):.3f} | "
              f"phases med/p99: {ph}")
        it, mp = np.asarray(r["iters"]), np.asarray(r["ph"].get("mpc", [0.0] * len(r["iters"])))
        by = ", ".join(f"{n} steps: {np.sum(it == n)} x {1e3 * mp[it == n].mean():.3f}" for n in np.unique(it))
        print(f"{'':28s} mean NMPC time by Gauss-Newton steps per sample: {by}")
    if prof is not None:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(a.cprofile)
        print(s.getvalue())


def _one_step(lp):
    from llampc.control.controllers import Observation, Truth

    truth = Truth(lp.sim.true_theta(), lp.sim.true_mu(), lp.sim.params) if lp.controller.needs_truth else None
    lp._u = lp.controller.step(Observation(t=lp.sim.t, x=lp.x, u_prev=lp.u_prev, truth=truth))


def _advance(lp):
    res = lp.sim.step(lp._u)
    lp.x, lp.u_prev = res.x, res.u_applied


if __name__ == "__main__":
    main()
