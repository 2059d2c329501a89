"""Open-loop study of the look-back selection and the friction estimate (bounds, weights, gamma).

The true plant is the dynamic bicycle integrated with RK4 in 10 sub-steps (``llampc.vehicle.rk4``)
on the ORCA parameters with ``Df, Dr`` scaled by the schedule: 1.0 for 2 s, a sudden drop to 0.6
over 0.2 s, then a gradual decay of 2 % of nominal per second (0.5 at t = 7.2 s). Inputs are
open-loop "racing" inputs: steering ``A(t) sin(2 pi 0.7 t)`` with ``A`` between 0.1 and 0.3 rad
and throttle between 0.3 and 0.8 (the car runs at 1.5-3 m/s and the tyres slide in the corners).
For every bank (N models sampled in the bounds, one seed) and weighting, ``LookBack`` (W = 10)
selects a model every step; the raw ``mu_bar`` of the selection is smoothed with several gammas
(and the mean of the K best) offline from the same run.

Printed per configuration: |mu error| at 0.3 s / 0.5 s after the drop ends (t = 2.5 s / 2.7 s),
mean |error| before the drop (0.5-2 s) and after settling (2.7 s - end), max |error| after 2.7 s.

    python benchmarks/study_lookback.py [--n 20000] [--seed 0] [--seeds 5] [--backend auto]
        [--bounds 0.3,1.3:0.1 ...] [--weights unit invvar ...] [--noise 0] [--quick]

Results (N = 20000, noise-free observations; means over bank seeds, K = 1 unless said):
* other six parameters +-10 / +-15 / +-20 / +-50 %  (Df, Dr in [0.3, 1.3], unit weights, gamma 0.3,
  seeds 10-15 and 0-3): mean |mu err| after 2.7 s 0.020 / 0.028 / 0.039 / 0.15 -- the tyres use
  ~50 % of their grip in this run, so only B C D is identifiable and loose B, C bounds let D drift.
* Df, Dr in [0.3, 1.3] vs [0.4, 1.2] vs [0.2, 2.0] (+-20 %): 0.039 / 0.034 / 0.033: the width of the
  tyre-force range matters much less than that of the other parameters.
* weights unit / [0,0,0,1,1,0.01] / inverse variance (+-10 %): 0.020 / 0.019 / 0.019 (no winner;
  unit = the paper's norm). gamma 1 / 0.5 / 0.3 / 0.1: 0.026 / 0.023 / 0.020 / 0.019, but gamma 0.1
  is 0.08-0.12 off 0.3 s after the drop. K = 10 best models: about half the K = 1 errors.
* defaults (D [0.3, 1.3], others +-10 %, unit weights, gamma 0.3), fresh seeds 20-25: |err| 0.5 s
  after the drop 0.005 (worst 0.011), after 2.7 s mean 0.022 (worst 0.029), max 0.069 (worst 0.092).
* with observation noise (--noise 1: 1 mm, 1 mrad, 1 cm/s, 0.1 rad/s) the default W = 10 is far too
  short: mean error 0.14 after the drop.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from llampc.adaptation import DEFAULT_WEIGHTS, BankBounds, LookBack, sample_bank
from llampc.adaptation.kernels import make_kernel
from llampc.vehicle import ORCA, get_model, rk4

DT = 0.02
T_END = 7.0


def grip(t: float) -> float:
    """Scale of Df, Dr at time t (s)."""
    if t < 2.0:
        return 1.0
    if t < 2.2:
        return 1.0 - 0.4 * (t - 2.0) / 0.2
    return 0.6 - 0.02 * (t - 2.2)


def inputs(t: float) -> np.ndarray:
    amp = 0.2 + 0.1 * np.sin(2 * np.pi * 0.13 * t)
    return np.array([0.55 + 0.25 * np.sin(2 * np.pi * 0.3 * t + 1.0), amp * np.sin(2 * np.pi * 0.7 * t)])


def simulate(p=ORCA, t_end=T_END, noise=0.0, rng=None):
    """States (K+1, 6), inputs (K, 6), true mu (K+1,) of the open-loop run."""
    f = get_model("dynamic").numpy
    k = int(round(t_end / DT))
    xs = np.zeros((k + 1, 6))
    xs[0] = [0, 0, 0, 1.0, 0, 0]
    us = np.zeros((k, 2))
    mus = np.zeros(k + 1)
    mus[0] = p.mu
    for i in range(k):
        t = i * DT
        s = grip(t)
        us[i] = inputs(t)
        xs[i + 1] = rk4(f, xs[i], us[i], p.scaled(Df=s, Dr=s).theta, p.fixed, DT, 10)
        mus[i + 1] = p.mu * grip(t + DT)
    obs = xs if noise == 0 else xs + noise * rng.standard_normal(xs.shape) * np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-1])
    return xs, obs, us, mus


def inverse_variance_weights(bank, obs, us, backend="auto"):
    """1 / mean squared one-step error of the bank's models per state component."""
    mse = np.zeros(6)
    for i in range(6):
        w = np.zeros(6)
        w[i] = 1.0
        k = make_kernel(bank, w, backend)
        mse[i] = np.mean([np.mean(k.step(obs[j], us[j], obs[j + 1], DT)) for j in range(0, 100, 5)])
    return 1.0 / mse


def run(bank, obs, us, weights, backend="auto", K=10):
    look = LookBack(bank, 10, weights, backend)
    mu = bank.mu
    k = us.shape[0]
    raw = np.full(k + 1, np.nan)
    rawk = np.full(k + 1, np.nan)
    for i in range(k):
        j = look.update(obs[i], us[i], obs[i + 1])
        if j is not None:
            raw[i + 1] = mu[j]
            rawk[i + 1] = np.mean(mu[look.best_k(K)])
    return raw, rawk


def smooth(raw, gamma, mu0=1.0):
    out = np.empty_like(raw)
    m = mu0
    for i, r in enumerate(raw):
        if np.isfinite(r):
            m = gamma * r + (1 - gamma) * m
        out[i] = m
    return out


def metrics(est, mus):
    t = np.arange(mus.size) * DT
    err = np.abs(est - mus)
    at = lambda s: err[int(round(s / DT))]
    pre = (t >= 0.5) & (t < 2.0)
    post = t >= 2.7
    jitter = np.mean(np.abs(np.diff(est[post])))
    return at(2.5), at(2.7), err[pre].mean(), err[post].mean(), err[post].max(), jitter


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--noise", type=float, default=0.0, help="observation noise scale (1 = 1 mm, 1 mrad, 1 cm/s, 0.1 rad/s)")
    ap.add_argument("--seeds", type=int, default=5, help="number of bank seeds")
    ap.add_argument("--bounds", nargs="+", help="bank boxes 'lo,hi:others', e.g. 0.4,1.2:0.1 (Df, Dr in "
                    "[lo, hi] x nominal, the other six within 1 +- others)")
    ap.add_argument("--weights", nargs="+", choices=["unit", "vel+yaw", "vel+yaw/10", "invvar"])
    ap.add_argument("--quick", action="store_true", help="defaults only")
    a = ap.parse_args(argv)
    xs, obs, us, mus = simulate(noise=a.noise, rng=np.random.default_rng(a.seed + 100))
    print(f"plant: vx {xs[:, 3].min():.2f}..{xs[:, 3].max():.2f} m/s, |vy| max {np.abs(xs[:, 4]).max():.2f} m/s, "
          f"|omega| max {np.abs(xs[:, 5]).max():.2f} rad/s; mu true {mus[0]:.3f} -> {mus[-1]:.3f}")
    from llampc.vehicle.dynamics import dynamic_bicycle_forces
    th = np.array([ORCA.scaled(Df=grip(i * DT), Dr=grip(i * DT)).theta for i in range(us.shape[0])])
    _, ffy, fry, _, _ = dynamic_bicycle_forces(xs[:-1], us, th, ORCA.fixed)
    print(f"tyre use |Ffy|/Df: mean {np.mean(np.abs(ffy) / th[:, 4]):.2f}, >0.9 in {np.mean(np.abs(ffy) / th[:, 4] > 0.9):.0%} "
          f"of steps; |Fry|/Dr mean {np.mean(np.abs(fry) / th[:, 5]):.2f}, >0.9 in {np.mean(np.abs(fry) / th[:, 5] > 0.9):.0%}")
    bounds = {"D[0.3,1.3] o+-20%": BankBounds.uniform((0.3, 1.3), 0.2),
              "D[0.4,1.2] o+-20%": BankBounds.uniform((0.4, 1.2), 0.2),
              "D[0.2,2.0] o+-20%": BankBounds.uniform((0.2, 2.0), 0.2),
              "D[0.4,1.2] o+-10%": BankBounds.uniform((0.4, 1.2), 0.1),
              "D[0.3,1.3] o+-50%": BankBounds.uniform((0.3, 1.3), 0.5),
              "D[0.2,2.0] o+-50%": BankBounds.uniform((0.2, 2.0), 0.5)}
    weights = {"unit": np.ones(6), "vel+yaw": np.array([0, 0, 0, 1, 1, 1.0]),
               "vel+yaw/10": np.array([0, 0, 0, 1, 1, 0.01]), "invvar": None}
    if a.bounds:
        bounds = {}
        for spec in a.bounds:
            d, o = spec.split(":")
            lo, hi = (float(v) for v in d.split(","))
            bounds[f"D[{lo:g},{hi:g}] o+-{float(o) * 100:g}%"] = BankBounds.uniform((lo, hi), float(o))
    if a.weights:
        weights = {k: weights[k] for k in a.weights}
    if a.quick:
        bounds = {"default": BankBounds()}
        weights = {"default": np.asarray(DEFAULT_WEIGHTS)}
    seeds = range(a.seed, a.seed + a.seeds)
    print(f"\nN = {a.n}, W = 10, bank seeds {list(seeds)}; |mu err| at t=2.5 s, 2.7 s; mean before the drop "
          f"(0.5-2 s); mean and max after 2.7 s; mean |d mu| per step after 2.7 s. 'mean' over seeds, 'worst' = "
          f"max over seeds")
    hdr = (f"{'bounds':18s} {'weights':10s} {'gamma':>5s} {'K':>2s} | {'e(2.5)':>6s} {'e(2.7)':>6s} {'pre':>6s} "
           f"{'post':>6s} {'max':>6s} {'jit':>6s} | worst: {'e(2.7)':>6s} {'post':>6s} {'max':>6s}")
    print(hdr)
    print("-" * len(hdr))
    for bname, b in bounds.items():
        inside = b.contains(np.array([ORCA.scaled(Df=s, Dr=s).theta for s in (1.0, 0.5)])).all()
        res: dict = {}
        t0 = time.perf_counter()
        for seed in seeds:
            bank = sample_bank(a.n, b, np.random.default_rng(seed))
            for wname, w in weights.items():
                w = inverse_variance_weights(bank, obs, us, a.backend) if w is None else w
                raw, rawk = run(bank, obs, us, w, a.backend)
                for gamma in (1.0, 0.5, 0.3, 0.1):
                    for K, r in ((1, raw), (10, rawk)):
                        res.setdefault((wname, gamma, K), []).append(metrics(smooth(r, gamma), mus))
        for (wname, gamma, K), ms in res.items():
            ms = np.array(ms)
            mean, worst = ms.mean(0), ms.max(0)
            print(f"{bname:18s} {wname:10s} {gamma:5.2f} {K:2d} | " + " ".join(f"{v:6.3f}" for v in mean)
                  + f" |        {worst[1]:6.3f} {worst[3]:6.3f} {worst[4]:6.3f}")
        print(f"  (truth inside bounds: {inside}; {time.perf_counter() - t0:.1f} s)")
    if not a.quick:
        bank = sample_bank(a.n, BankBounds(), np.random.default_rng(a.seed))
        print("inverse-variance weights (default bounds):", np.array2string(
            inverse_variance_weights(bank, obs, us, a.backend), precision=3))


if __name__ == "__main__":
    main()
