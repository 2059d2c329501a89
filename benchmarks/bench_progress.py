"""Per-step cost of the race's progress reporting (llampc.progress on tqdm) as the race loop calls it.

1. The reporter alone: races of 1500 steps (3 laps of 20 m in 30 s at Ts = 20 ms), 100 races per
   figure, best of 5, with the reporter off, writing lines to a log, and drawing a terminal bar;
   beside it the hand-written ``runner._Progress`` it replaced, called as the old loop called it.
2. A real race (nominal MPC on the oval, 300 steps) with ``progress`` on and off, 8 times each in
   alternating order: the loop's wall time per step.

Usage: python benchmarks/bench_progress.py
"""

import contextlib
import io
import os
import time
from types import SimpleNamespace

import numpy as np

from llampc.experiments.runner import (
    RaceSettings,
    TraceRecorder,
    _race_status,
    _RaceProgress,
    run_race,
)
from llampc.progress import progress


class Tty(io.StringIO):
    def isatty(self):
        return True


STEPS, RACES = 1500, 100
SETTINGS = RaceSettings(laps=3)          # time limit 60 s
LENGTH = 20.0
RESULTS = [SimpleNamespace(t=(k + 1) * 0.02, s=(k + 1) / STEPS * 3 * LENGTH, lap=0, mu_true=0.9)
           for k in range(STEPS)]


def new_reporter(enabled, file):
    total = 0.0
    for _ in range(RACES):
        rec = TraceRecorder()
        with progress(_RaceProgress.SCALE, "race", status=lambda rec=rec: _race_status(rec, 3),
                      enabled=enabled, file=file) as bar:
            tick = _RaceProgress(bar, SETTINGS, LENGTH)
            t0 = time.perf_counter()
            for r in RESULTS:
                tick(r)
            total += time.perf_counter() - t0
    return total / (STEPS * RACES)


class OldProgress:
    """``runner._Progress`` before llampc.progress (writing to ``stream`` instead of a terminal)."""

    def __init__(self, enabled, stream):
        self.enabled, self._last, self.stream = enabled, 0.0, stream

    def update(self, t, lap, laps, v, mu_est, mu_true, force=False):
        if not self.enabled:
            return
        now = time.monotonic()
        if force or now - self._last > 0.2:
            self._last = now
            self.stream.write(f"\r  t {t:6.2f} s  lap {min(lap + 1, laps)}/{laps}  v {v:4.2f} m/s  "
                              f"mu est {mu_est:5.3f} true {mu_true:5.3f}   ")


def old_reporter(enabled):
    p, x = OldProgress(enabled, io.StringIO()), np.zeros(6)
    t0 = time.perf_counter()
    for _ in range(RACES):
        for r in RESULTS:
            p.update(r.t, r.lap, 3, x[3], 0.8, r.mu_true)
    return (time.perf_counter() - t0) / (STEPS * RACES)


def empty_loop():
    t0 = time.perf_counter()
    for _ in range(RACES):
        for _r in RESULTS:
            pass
    return (time.perf_counter() - t0) / (STEPS * RACES)


def reporter_alone():
    runs = {k: [] for k in ("empty", "off", "log", "tty", "old off", "old tty")}
    for _ in range(5):
        runs["empty"].append(empty_loop())
        runs["off"].append(new_reporter(False, io.StringIO()))
        runs["log"].append(new_reporter(True, io.StringIO()))
        runs["tty"].append(new_reporter(True, Tty()))
        runs["old off"].append(old_reporter(False))
        runs["old tty"].append(old_reporter(True))
    base = min(runs.pop("empty"))
    print("reporter per step above an empty loop [ns], best of 5: "
          + ", ".join(f"{k} {(min(v) - base) * 1e9:.0f}" for k, v in runs.items()))


def real_race():
    race = RaceSettings(track="oval", controller="nominal", scenario="constant", laps=100, max_time=6.0)
    per = {True: [], False: []}
    with open(os.devnull, "w") as null, contextlib.redirect_stderr(null):
        for rep in range(8):
            for on in ((False, True) if rep % 2 else (True, False)):
                r = run_race(race, progress=on)
                per[on].append(r.summary["wall_time_s"] / len(r.trace["t"]) * 1e3)
    print(f"real race, loop wall time per step [ms], median (min) of 8: progress off "
          f"{np.median(per[False]):.3f} ({min(per[False]):.3f}), on {np.median(per[True]):.3f} ({min(per[True]):.3f})")


if __name__ == "__main__":
    reporter_alone()
    real_race()
