"""How fast can any detector see the sudden friction drop under observation noise? A genie's bound.

For each drop cell (track, paper-exp2/3) and seed it races a controller under the ``orca`` observation
noise (state estimator on) and takes the plant's true states and applied inputs. From the true state at
the step before the drop's first step it integrates the plant open loop with the recorded inputs twice:
under H1, the true parameters of every step (this reproduces the recorded states: ``check`` is their
largest difference), and under H0, the parameters before the drop. With Gaussian observation noise of
known standard deviation sigma on the full state, the expected log-likelihood ratio of H1 over H0 after
``n`` observations is

    LLR(n) = 1/2 sum_{j <= n} |(x1_j - x0_j) / sigma|^2.

A genie that knows the state at the onset, both parameter sets, the onset and the inputs has more than
any real detector, which must also estimate the state and does not know the model. By Lorden's bound a
test with a mean run length of ARL steps between false alarms needs an LLR of about log(ARL), so the step
``n*`` at which LLR(n*) reaches log(ARL) bounds the detection lag from below. ``--oracle-at-bound`` also
races the filtered Oracle with ``[oracle] truth_delay = n*`` (ARL: one race): the Oracle that learns the
truth as late as that genie would.

``--noise-scale 0.5`` asks the same of a sensor half as noisy.

Usage::

    python benchmarks/detection_bound.py --cells ethz:paper-exp2 --seeds 0 1 2 3 4 5 6 7 8 9 --oracle-at-bound
    python benchmarks/detection_bound.py --cells ethz:paper-exp2 ethz:paper-exp3 ethzmobil:paper-exp2 \
        ethzmobil:paper-exp3 --seeds 0 1 2 --controller oracle --json bound.json

Figures: benchmarks/README.md, "How early a drop can be seen under noise".
"""

from __future__ import annotations

import argparse
import json
import math
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from noise_robustness import LEVELS, TRACKS

ARLS = {"0.4 s": 20, "2 s": 100, "a race": 1500}
"""Mean run lengths between false alarms [steps at 50 Hz] the bound is given for."""
STEPS = 15
"""Steps after the onset over which the LLR is accumulated."""


def _sigma(scale: float) -> np.ndarray:
    """The observation noise std of the races: the ``orca`` level times ``scale`` (``--noise-scale``)."""
    return np.asarray(LEVELS["orca"], float) * scale


def _race(track: str, scenario: str, controller: str, seed: int, tables: dict, scale: float):
    from llampc.experiments.runner import RaceSettings, run_race

    settings = RaceSettings(track=TRACKS.get(track, track), controller=controller, scenario=scenario, seed=seed,
                            state_noise=_sigma(scale).tolist())
    return run_race(settings, {"estimator": {"mode": "on"}, **tables})


def bound(job) -> dict:
    """The genie's LLR after the drop of one race, and the lags ``n*`` per ARL."""
    from llampc.experiments.runner import RaceSettings
    from llampc.simulation.plant import make_stepper
    from llampc.vehicle import ORCA

    track, scenario, controller, seed, scale = job
    result = _race(track, scenario, controller, seed, {}, scale)
    tr = {k: np.asarray(v) for k, v in result.trace.items()}
    X = np.stack([tr[k] for k in ("x", "y", "psi", "vx", "vy", "omega")], 1)
    U = np.stack([tr["d"], tr["delta"]], 1)
    mu = tr["mu_true"]
    falls = np.flatnonzero(np.diff(mu) < -1e-9)
    if not falls.size:
        raise ValueError(f"{track} {scenario}: no friction drop in the race")
    tau = int(falls[0]) + 1  # the first trace row whose step ran on dropped parameters
    defaults = RaceSettings()  # the races above run at its dt and plant substeps
    step = make_stepper("dynamic", dt=defaults.dt, substeps=defaults.plant_substeps)
    theta0 = np.asarray(ORCA.theta, float)

    def theta(m: float) -> np.ndarray:  # the scenarios scale Df, Dr only
        th = theta0.copy()
        th[4:6] *= m / mu[0]
        return th

    sigma = _sigma(scale)
    x0, x1, llr, check = X[tau - 1].copy(), X[tau - 1].copy(), [], 0.0
    for j in range(min(STEPS, len(mu) - tau)):
        k = tau + j
        x1, x0 = step(x1, U[k], theta(mu[k])), step(x0, U[k], theta(mu[tau - 1]))
        check = max(check, float(np.abs(x1 - X[k]).max()))
        d = (x1 - x0) / sigma
        llr.append(0.5 * float(d @ d))
    if check > 1e-9:  # H1 must reproduce the plant, else the parameters above are not the plant's
        raise ValueError(f"{track} {scenario} seed {seed}: H1 is {check:.1e} from the recorded states")
    cum = np.cumsum(llr)
    lags = {name: (int(np.argmax(cum >= math.log(arl))) + 1 if np.any(cum >= math.log(arl)) else None)
            for name, arl in ARLS.items()}
    return {"track": track, "scenario": scenario, "controller": controller, "seed": seed, "noise_scale": scale,
            "onset_t": float(tr["t"][tau]), "onset_vx": float(X[tau, 3]), "check": check,
            "off_s": float(result.summary["violation_time_s"]), "llr": cum.tolist(), "lags": lags}


def oracle_at(row: dict) -> dict:
    """The filtered Oracle with ``truth_delay`` = the genie's lag for one false alarm per race."""
    lag = row["lags"]["a race"]
    if lag is None:
        return dict(row, oracle_delay=None, oracle_off_s=None)
    result = _race(row["track"], row["scenario"], "oracle", row["seed"], {"oracle": {"truth_delay": lag}},
                   row["noise_scale"])
    return dict(row, oracle_delay=lag, oracle_off_s=float(result.summary["violation_time_s"]),
                oracle_end=result.summary["end_reason"])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", nargs="+", default=["ethz:paper-exp2"], help="TRACK:SCENARIO with a sudden drop")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--controller", default="lla", choices=("lla", "oracle"), help="whose race gives the trajectory")
    ap.add_argument("--oracle-at-bound", action="store_true",
                    help="also race the filtered Oracle with truth_delay = the lag for one false alarm per race")
    ap.add_argument("--noise-scale", type=float, default=1.0,
                    help="the races' observation noise: the orca level times this (0.5: a sensor half as noisy)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", help="write the rows to this file")
    a = ap.parse_args(argv)
    if not a.noise_scale > 0:
        ap.error("--noise-scale must be > 0")
    jobs = [(*cell.split(":", 1), a.controller, seed, a.noise_scale) for cell in a.cells for seed in a.seeds]
    with ProcessPoolExecutor(a.jobs) as ex:
        rows = list(ex.map(bound, jobs))
        if a.oracle_at_bound:
            rows = list(ex.map(oracle_at, rows))
    print("# genie lag n* [observations after the drop's first step] for a mean run length between false "
          "alarms of 0.4 s / 2 s / a race; LLR after 1..6 observations")
    for r in rows:
        lags = " / ".join("-" if v is None else str(v) for v in r["lags"].values())
        extra = ""
        if "oracle_delay" in r and r["oracle_delay"] is not None:
            extra = f" | Oracle delayed {r['oracle_delay']}: off {r['oracle_off_s']:.2f} s ({r['oracle_end']})"
        print(f"{r['track']:9s} {r['scenario']} seed {r['seed']:2d}: onset {r['onset_t']:.2f} s at "
              f"{r['onset_vx']:.2f} m/s, {r['controller']} off {r['off_s']:.2f} s | n* {lags} | LLR "
              + " ".join(f"{v:.1f}" for v in r["llr"][:6]) + extra + f" (check {r['check']:.0e})")
    for cell in a.cells:
        track, sc = cell.split(":", 1)
        lag = [r["lags"]["a race"] for r in rows if (r["track"], r["scenario"]) == (track, sc)]
        known = [v for v in lag if v is not None]
        print(f"# {cell}: n* (one false alarm per race) median {np.median(known) if known else float('nan'):.1f}, "
              f"range {min(known, default=0)}-{max(known, default=0)}, >= 4 in {sum(v >= 4 for v in known)} "
              f"of {len(lag)}, none within {STEPS} in {lag.count(None)}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
