"""Fit of the full-size bicycle (vehicle preset ``fullsize``) to the CommonRoad multibody plant.

Runs on the plant (``llampc.simulation.commonroad``, vehicle 2, BMW 320i, RK4 4 substeps):

* drive and resistance: straight-line runs at constant command ``d`` in {1, 0.5, 0, -0.5, -1}
  from several speeds; least squares of ``m dvx/dt = (Cm1 - Cm2 vx) d - Cr0 - Cr2 vx^2`` (the
  bicycle's drive law) over the samples above 5 m/s;
* tyres: slow steering ramps at held speeds (15, 25, 35 m/s; quasi-steady cornering up to and past
  the peak lateral force); the axle lateral forces follow from the bicycle's equations with the
  measured accelerations (``Ffy cos(delta) = m (dvy/dt + vx omega) lr / L + Iz domega/dt / L``,
  ``Fry`` likewise), the slip angles from the bicycle's formulas with the plant's actual wheel
  angle; least squares of ``D sin(C atan(B alpha))`` per axle.

Prediction error: one-step (20 ms) prediction of the fitted bicycle (RK4, 10 substeps) from the
plant's observed states and commands on a validation run (a sinusoidal slalom at 25 m/s with a
braking phase) against the plant's next state.

The same fit at friction factors 0.8 and 0.6 checks the Oracle's refit rule (``Df, Dr x f``,
``Bf, Br / f``; ``llampc.simulation.commonroad``) against fits; :func:`tyre_rule_check` checks it
directly on the plant's tyre formula (CommonRoad ``formula_lateral``: ``K_y = p_ky1 F_z`` does not
depend on the friction, ``D_y = p_dy1 F_z`` does), where it is exact: the fits' 16-17 % on ``D`` at
f = 0.6 is the fit's extrapolation of a peak the ramps never reach, not the rule (benchmarks/README.md).

Usage: ``python benchmarks/fit_fullsize.py [--factor F ...]`` (about a minute per factor).
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
from scipy.optimize import least_squares, lsq_linear

from llampc.simulation import SimulationError
from llampc.simulation.commonroad import CommonRoadPlant
from llampc.simulation.friction import FrictionSchedule
from llampc.vehicle import get_model, rk4
from llampc.vehicle.presets import FULLSIZE, get_preset

DT = 0.02
SHAPE = 1.3507
"""The tyre model's lateral shape factor ``p_cy1`` (CommonRoad ``parameters_tire``)."""


def _plant(factor: float) -> CommonRoadPlant:
    sched = FrictionSchedule(kind="linear", onset="t>=0", factor=factor, duration=1e-9) if factor != 1 else None
    return CommonRoadPlant(schedule=sched, dt=DT, substeps=4, vehicle=get_preset("fullsize"))


def _record(plant, x0, command, steps):
    """Run ``command(k, x) -> u`` for ``steps``: arrays of states (steps+1, 6), commands, wheel angles."""
    plant.reset(x0)
    xs, us, ws = [plant.x], [], [plant.mb_state[2]]
    for k in range(steps):
        u = command(k, xs[-1])
        try:
            r = plant.step(u)
        except SimulationError:  # the car spun: keep the run until then
            break
        if abs(r.x[2]) > 1.0 or abs(r.x[4]) > 5.0:
            break
        xs.append(r.x)
        us.append(r.u_applied)
        ws.append(plant.mb_state[2])
    return np.array(xs), np.array(us), np.array(ws)


def straight_runs(factor):
    """Samples ``(vx, d, dvx/dt)`` of constant-command straight runs."""
    out = []
    for d, v0, T in ((1.0, 6.0, 40.0), (0.5, 6.0, 30.0), (0.0, 50.0, 30.0), (-0.5, 48.0, 5.0), (-1.0, 48.0, 3.5),
                     (-0.2, 45.0, 8.0)):
        xs, us, _ = _record(_plant(factor), [0, 0, 0, v0, 0, 0], lambda k, x, d=d: [d, 0.0], int(T / DT))
        a = np.gradient(xs[:, 3], DT)[:-1]
        keep = xs[:-1, 3] > 5.0
        out.append(np.column_stack([xs[:-1, 3][keep], us[:, 0][keep], a[keep]]))
    return np.vstack(out)


def fit_drive(samples, m):
    """``Cr0, Cr2`` from the coasting samples (``d = 0``), then ``Cm1`` (``Cm2 = 0``) from the braking ones
    (``d < 0``): the bicycle's one linear law cannot hold both the plant's ABS-limited braking and its
    power-limited drive, and braking is what keeps the car on the track (the drive is then
    overestimated at speed: the RMS error per regime is reported)."""
    v, d, a = samples.T
    coast, brake = d == 0, d < 0
    res = lsq_linear(np.column_stack([-np.ones(coast.sum()), -v[coast] ** 2]), m * a[coast], bounds=(0.0, np.inf)).x
    Cr0, Cr2 = map(float, res)
    rhs = m * a[brake] + Cr0 + Cr2 * v[brake] ** 2
    Cm1 = float(np.sum(rhs * d[brake]) / np.sum(d[brake] ** 2))
    pred = (Cm1 * d - Cr0 - Cr2 * v * v) / m
    rms = {k: float(np.sqrt(np.mean((pred[sel] - a[sel]) ** 2))) for k, sel in
           (("drive", d > 0), ("coast", coast), ("brake", brake))}
    return dict(Cm1=Cm1, Cm2=0.0, Cr0=Cr0, Cr2=Cr2), rms


def corner_runs(factor, p):
    """Samples ``(alpha_f, Ffy, alpha_r, Fry)`` of steering ramps at held speeds."""
    out = []
    for v in (15.0, 25.0, 35.0):
        rate = 0.9 * (9.81 * 1.3 / v**2) * p.wheelbase / 20.0  # past the friction limit in ~20 s

        def cmd(k, x, v=v, rate=rate):
            return [float(np.clip(0.5 * (v - x[3]), -1, 1)), rate * k * DT]
        xs, us, ws = _record(_plant(factor), [0, 0, 0, v, 0, 0], cmd, int(22.0 / DT))
        x, w = xs[:-1], ws[:-1]
        dvy, dom = np.gradient(xs[:, 4], DT)[:-1], np.gradient(xs[:, 5], DT)[:-1]
        vx, vy, om = x[:, 3], x[:, 4], x[:, 5]
        L = p.lf + p.lr
        lat = p.m * (dvy + vx * om)
        ffy = (lat * p.lr + p.Iz * dom) / L / np.cos(w)
        fry = (lat * p.lf - p.Iz * dom) / L
        af = w - np.arctan2(om * p.lf + vy, vx)
        ar = np.arctan2(om * p.lr - vy, vx)
        keep = (np.arange(len(vx)) < len(vx) - 25) & (vx > 5.0)  # not the last 0.5 s before a spin
        out.append(np.column_stack([af, ffy, ar, fry])[keep])
    return np.vstack(out)


def fit_tyre(alpha, force, D0, C=SHAPE):
    """``(B, C, D)`` of ``D sin(C atan(B alpha))``: the shape ``C`` is the tyre model's ``p_cy1`` (the
    ramps reach the peak only briefly before the car spins, too little to identify ``C`` as well)."""
    def res(q):
        B, D = q
        return D * np.sin(C * np.arctan(B * alpha)) - force
    sol = least_squares(res, [10.0, D0], bounds=([0.5, 0.1 * D0], [60.0, 3 * D0]))
    rms = float(np.sqrt(np.mean(sol.fun ** 2)))
    return (float(sol.x[0]), C, float(sol.x[1])), rms


def tyre_rule_check(factor: float = 0.6) -> float:
    """Largest |error| [N], over slip angles to 0.3 rad and the static axle loads, of the rule applied to
    the plant's pure lateral tyre curve at friction 1 against the curve at ``factor`` (``p_dy1 x factor``)."""
    from vehiclemodels.utils.tire_model import formula_lateral

    from llampc.simulation.commonroad import vehicle_parameters

    tyre = vehicle_parameters(2).tire
    p = FULLSIZE
    worst = 0.0
    for fz in (p.m * 9.81 * p.lr / (p.lf + p.lr) / 2, p.m * 9.81 * p.lf / (p.lf + p.lr) / 2):  # one wheel
        C, E, D = tyre.p_cy1, tyre.p_ey1, tyre.p_dy1 * fz
        B = tyre.p_ky1 * fz / (C * D)
        for alpha in np.linspace(-0.3, 0.3, 121):
            x = B / factor * alpha  # the rule: D x f, B / f, the shape C, E kept
            rule = factor * D * math.sin(C * math.atan(x - E * (x - math.atan(x))))
            tyre.p_dy1 = D / fz * factor
            try:
                plant = formula_lateral(alpha, 0.0, fz, tyre)[0]
            finally:
                tyre.p_dy1 = D / fz
            worst = max(worst, abs(rule - plant))
    return worst


def fit(factor=1.0):
    p = FULLSIZE
    drive, drive_rms = fit_drive(straight_runs(factor), p.m)
    c = corner_runs(factor, p)
    (Bf, Cf, Df), rms_f = fit_tyre(c[:, 0], c[:, 1], 0.5 * p.m * 9.81)
    (Br, Cr, Dr), rms_r = fit_tyre(c[:, 2], c[:, 3], 0.5 * p.m * 9.81)
    theta = dict(Bf=Bf, Br=Br, Cf=Cf, Cr=Cr, Df=Df, Dr=Dr, Cr0=drive["Cr0"], Cr2=drive["Cr2"])
    return dict(factor=factor, Cm1=drive["Cm1"], Cm2=drive["Cm2"], theta=theta, drive_rms_mps2=drive_rms,
                front_rms_N=rms_f, rear_rms_N=rms_r, mu=(Df + Dr) / (p.m * 9.81))


def prediction_error(params, factor=1.0):
    """RMS one-step prediction error of the bicycle ``params`` on a validation slalom."""
    def cmd(k, x):
        t = k * DT
        return [float(np.clip(0.5 * (25.0 - x[3]), -1, 1)) if t < 12 else -0.6, 0.06 * math.sin(1.2 * t)]
    xs, us, _ = _record(_plant(factor), [0, 0, 0, 25.0, 0, 0], cmd, int(15.0 / DT))
    f = get_model("dynamic").numpy
    pred = np.array([rk4(f, xs[k], us[k], params.theta, params.fixed, DT, 10) for k in range(len(us))])
    err = pred - xs[1:]
    names = ("x", "y", "psi", "vx", "vy", "omega")
    return {n: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, n in enumerate(names)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factor", type=float, nargs="*", default=[1.0, 0.8, 0.6])
    args = ap.parse_args()
    for f in args.factor:
        if f != 1:
            print(f"refit rule on the plant's tyre formula at f = {f}: max |error| {tyre_rule_check(f):.2e} N")
    fits = [fit(f) for f in args.factor]
    base = fits[0]
    for r in fits:
        print(json.dumps(r, indent=1))
        if r is not base:
            f = r["factor"] / base["factor"]
            rule = {k: base["theta"][k] * (f if k in ("Df", "Dr") else 1 / f if k in ("Bf", "Br") else 1)
                    for k in ("Bf", "Br", "Df", "Dr")}
            print("refit / rule:", {k: round(r["theta"][k] / v, 3) for k, v in rule.items()})
    from llampc.vehicle import VehicleParams
    fitted = VehicleParams(lf=FULLSIZE.lf, lr=FULLSIZE.lr, m=FULLSIZE.m, Iz=FULLSIZE.Iz, Cm1=base["Cm1"],
                           Cm2=base["Cm2"], **base["theta"])
    print("one-step prediction RMS, fitted:", json.dumps(prediction_error(fitted)))
    print("one-step prediction RMS, preset:", json.dumps(prediction_error(FULLSIZE)))


if __name__ == "__main__":
    main()
