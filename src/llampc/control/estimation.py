"""State estimation: an extended Kalman filter between the (noisy) observed state and the controller.

A real car never feeds raw sensor readings to its MPC: the ORCA test bed's vision system itself
estimates positions and velocities. :class:`StateEstimator` filters the observed
``[x, y, psi, vx, vy, omega]`` with one of two process models:

* ``kinematic``: position and heading integrate the estimated velocities (midpoint heading);
  ``vx, vy, omega`` follow a random walk. No tyre model, so a wrong friction cannot bias it.
* ``dynamic``: the dynamic bicycle driven by the applied input, with the parameters the controller
  predicted with in its last step (``theta = "controller"``: the Oracle's true ones, LLA-MPC's
  selected models) or the nominal ORCA ones (``theta = "nominal"``).

The measurement is the full state (``H = I``) with the noise std ``measurement_std``. It runs on
the controller side (the Oracle and LLA-MPC get the same one); the race runner puts it between the
observation and the controller when ``[estimator] mode`` asks for it (see :func:`build_estimator`).
Figures of its effect: benchmarks/README.md and ``benchmarks/noise_robustness.py``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..settings import integer, non_negative, one_of, setting, validate
from ..vehicle import ORCA
from ..vehicle.dynamics import dynamic_bicycle
from ..vehicle.integrators import rk4

MODES = ("auto", "on", "off")
MODELS = ("kinematic", "dynamic")
DEFAULT_PROCESS_STD = {"dynamic": (0.0005, 0.0005, 0.001, 0.01, 0.01, 0.05),
                       "kinematic": (0.002, 0.002, 0.004, 0.15, 0.15, 0.6)}
"""Process noise per model when ``process_std`` is not set: chosen on a recorded noisy race (the
filter's error against the plant; see benchmarks/README.md). The dynamic model predicts the
velocities from the input, the kinematic one does not, so its velocities need a larger one."""
MIN_STD = 1e-6
"""Floor on every measurement std in the filter (a zero-noise component is taken as exact but
keeps the innovation covariance invertible)."""


def _stds(v, n: int = 6):
    if v is None:
        return None
    if len(v) != n or any(not math.isfinite(x) or x < 0 for x in v):
        return f"must be {n} finite standard deviations >= 0 for [x, y, psi, vx, vy, omega]"
    return None


def _fraction(v):
    return None if 0 < v < 1 else "must be in (0, 1)"


def _zero_or_slip(v):
    return None if v == 0 or 0.05 <= v <= math.pi / 2 else "must be 0 (off) or in [0.05, pi / 2]"


def _zero_or_at_least_one(v):
    return None if v == 0 or v >= 1 else "must be 0 (off) or >= 1"


@dataclass(frozen=True)
class EstimatorSettings:
    """The ``[estimator]`` table of a race: the state estimator in front of the controller."""

    mode: str = setting("auto", "state estimator between the observation and the controller: auto (on when "
                                "state_noise is set, off otherwise) | on | off", check=one_of(*MODES))
    model: str = setting("dynamic", "process model: kinematic (the pose integrates the velocities, vx, vy, "
                                      "omega a random walk: no tyre model) | dynamic (the nominal dynamic "
                                      "bicycle driven by the applied input)", check=one_of(*MODELS))
    theta: str = setting("controller", "parameters of the dynamic model: controller (those the controller predicted "
                                       "with in its last step: the Oracle's truth, LLA-MPC's selected models) | "
                                       "nominal (the ORCA parameters)", check=one_of("controller", "nominal"))
    measurement_std: list[float] | None = setting(None, "std. dev. of the measurement noise on [x, y, psi, vx, "
                                                        "vy, omega] the filter assumes (none = the race's "
                                                        "state_noise)", check=_stds)
    process_std: list[float] | None = setting(None, "std. dev. of the process noise per control step on [x, y, psi, "
                                                    "vx, vy, omega]: what the process model cannot predict in one "
                                                    "step (none = DEFAULT_PROCESS_STD of the model)", check=_stds)

    adapt_steps: float = setting(10.0, "time constant [steps] of the innovation matching that raises the process noise "
                                      "of a velocity component whose recent innovations are larger than the filter expects "
                                      "(a model gone wrong: a friction drop the controller has not caught yet); "
                                      "0 = a fixed process noise", check=_zero_or_at_least_one)

    fall_window: int = setting(0, "friction-fall margin (only with the estimator running): steps over which the fall of "
                                  "the controller's friction estimate from its highest value is measured; 0 = off "
                                  "(the default: it moves spins rather than removing them, see benchmarks/README.md), "
                                  "10 = the tuned window",
                               check=integer(0))
    fall_threshold: float = setting(0.12, "friction-fall margin: a fall of more than this is taken for a sudden drop "
                                          "still going on, and the planner plans on the estimate less the fall (its "
                                          "speeds then lead the estimate's lag, as the look-back's drop detector does "
                                          "without noise)", check=_fraction)
    fall_cap: float = setting(0.15, "friction-fall margin: the most taken off the estimate", check=_fraction)
    rear_slip_max: float = setting(0.75, "with the estimator running (observation noise): the NMPC's soft rear-slip "
                                         "bound ([mpc] rear_slip_max: |alpha_r| below this fraction of the model's "
                                         "rear peak slip) unless the [mpc] table sets one; a margin against the "
                                         "spins noise causes (benchmarks/README.md, 'The flick of ETHZMobil under "
                                         "noise'); 0 = none. Not for APACRace (no tyre model)",
                                   check=non_negative)
    rear_slip_from_stage: int = setting(10, "with rear_slip_max: the first predicted stage the bound holds at ([mpc] "
                                            "stability_from_stage) unless the [mpc] table sets one: 10 of the 20 "
                                            "bounds only the plan's end, so the car may drift at the tyre's peak "
                                            "now but not plan a spin (benchmarks/README.md, 'Measurement noise on "
                                            "ETHZMobil: a bound on the plan's end'); 1 = every stage",
                                        check=integer(1))
    path: str = setting("per-mu", "with the estimator running: the min-time reference's [planner] path unless "
                        "the [planner] table sets one; 'per-mu' (as noise-free; with max_slip and path_hysteresis "
                        "below: benchmarks/README.md, 'The per-mu paths under noise', and the noisy defaults of "
                        "2026-12-17) or 'fixed' (the nominal lap's path at every friction: the noisy default "
                        "before, whose low-grip laps cost the filtered Oracle up to 4.7 %)",
                        check=one_of("fixed", "per-mu"))
    max_slip: float = setting(0.45, "with the estimator running: the min-time reference's [planner] max_slip (bound "
                              "on the planned laps' body slip [rad]) unless the [planner] table sets one; a line "
                              "the noisy races' rear-slip bound lets the MPC follow: the per-mu low-grip laps "
                              "drift past the rear tyre's peak in the hairpins (benchmarks/README.md, 'The "
                              "per-mu paths under noise'; 0.5 and 0.6 measured no better, 0.6 and 0.75 "
                              "spun); 0 = the planner's own", check=_zero_or_slip)
    path_hysteresis: float = setting(0.2, "with the estimator running: the min-time reference's [planner] "
                                     "path_hysteresis (the friction change that moves a per-mu path) unless the "
                                     "[planner] table sets one: a noisy friction estimate otherwise moves the "
                                     "path at nominal grip (benchmarks/README.md, 'The per-mu paths under "
                                     "noise'); 0 = the planner's own", check=non_negative)
    path_window: int = setting(0, "with the estimator running: the min-time reference's [planner] path_window "
                               "(the per-mu path also settles to the median of the estimates since its last "
                               "move) unless the [planner] table sets one: under noise a false drop detection "
                               "plunges the estimate for a few steps, the path follows it and, with the large "
                               "path_hysteresis, stays on that lap's line (benchmarks/README.md, 'LLA-MPC on "
                               "the per-mu paths under noise'); 0 = the planner's own", check=integer(0))
    path_scaled_speeds: bool = setting(False, "with the estimator running: the min-time reference's [planner] "
                                       "path_scaled_speeds (the speeds on a per-mu path that did not follow the "
                                       "estimate down: at most its own lap's time-scaled) unless the [planner] "
                                       "table sets it: the noisy races' large path_hysteresis otherwise drives "
                                       "the lap's speeds at the estimate on a line of up to 0.2 more friction "
                                       "(benchmarks/README.md, 'LLA-MPC on the per-mu paths under noise')")
    model_detection: str = setting("held", "with the estimator running, LLA-MPC's model friction ([lookback] "
                                   "model_friction = 'estimate') during a drop detection: 'held' (the detector's "
                                   "held estimate, as the planner's) | 'smoothed' (the estimate before the hold: "
                                   "under noise most detections are false, and the planner's speeds alone take "
                                   "the true ones; benchmarks/README.md, 'LLA-MPC on the per-mu paths under "
                                   "noise')", check=one_of("held", "smoothed"))

    def __post_init__(self):
        validate(self)

    def enabled(self, state_noise) -> bool:
        """Whether the estimator runs in a race with observation noise ``state_noise`` (None: none)."""
        return self.mode == "on" or (self.mode == "auto" and state_noise is not None)


def _kinematic_step(X: np.ndarray, u, dt: float) -> np.ndarray:
    """One step of the kinematic process model for a batch of states ``X (n, 6)``."""
    psi_m = X[:, 2] + 0.5 * dt * X[:, 5]
    c, s = np.cos(psi_m), np.sin(psi_m)
    out = X.copy()
    out[:, 0] += dt * (X[:, 3] * c - X[:, 4] * s)
    out[:, 1] += dt * (X[:, 3] * s + X[:, 4] * c)
    out[:, 2] += dt * X[:, 5]
    return out


class StateEstimator:
    """Extended Kalman filter of the car's state from full-state observations.

    ``reset(x0)`` starts it at ``x0``; ``update(z, u_prev)`` predicts over one period with the input
    ``u_prev`` applied over it and corrects with the observation ``z``, returning the estimate.
    Non-finite components of ``z`` are not used, and stay non-finite in the returned state (so the
    controller's own handling of a missing observation still applies).
    """

    def __init__(self, settings: EstimatorSettings, measurement_std, dt: float, params=ORCA, substeps: int = 2):
        r = np.maximum(np.asarray(measurement_std, float), MIN_STD)
        self.settings, self.dt = settings, float(dt)
        self.R = np.diag(r ** 2)
        q = settings.process_std if settings.process_std is not None else DEFAULT_PROCESS_STD[settings.model]
        self.Q = np.diag(np.asarray(q, float) ** 2)
        self._theta, self._consts, self._substeps = params.theta, params.fixed, int(substeps)
        self._step_theta = self._theta
        self.x = None
        self.P = None

    def reset(self, x0) -> None:
        self.x = np.array(x0, float)
        self.P = self.R.copy()
        self._q = np.diag(self.Q).copy()                    # the process noise variance in use
        self._c = np.diag(self.Q + 2 * self.R).copy()       # mean squared innovation (EMA)

    def _predict_batch(self, X: np.ndarray, u) -> np.ndarray:
        if self.settings.model == "kinematic":
            return _kinematic_step(X, u, self.dt)
        return rk4(dynamic_bicycle, X, np.asarray(u, float), self._step_theta, self._consts, self.dt, self._substeps)

    def _predict(self, u) -> tuple[np.ndarray, np.ndarray]:
        """The predicted state and the Jacobian of the one-step model (forward differences)."""
        eps = 1e-6
        X = np.repeat(self.x[None, :], 7, axis=0)
        X[1:] += eps * np.eye(6)
        Y = self._predict_batch(X, u)
        return Y[0], ((Y[1:] - Y[0]) / eps).T

    def update(self, z, u_prev, theta=None) -> np.ndarray:
        """The estimate after the observation ``z``; ``theta``: the dynamic model's parameters for the
        step just made (with ``theta = "controller"``; None: the nominal ones)."""
        if self.x is None:
            raise RuntimeError("StateEstimator.update before reset")
        z = np.asarray(z, float)
        u = np.asarray(u_prev, float)
        use = self.settings.theta == "controller" and theta is not None and np.all(np.isfinite(theta))
        self._step_theta = np.asarray(theta, float) if use else self._theta
        if np.all(np.isfinite(self.x)) and np.all(np.isfinite(u)):
            x_pred, F = self._predict(u)
        else:  # no usable prediction: the observation alone
            x_pred, F = self.x, np.eye(6)
        P = F @ self.P @ F.T + np.diag(self._q)
        ok = np.isfinite(z)
        if np.any(ok):
            x_pred, P = self._correct(x_pred, P, z, ok)
        if not np.all(np.isfinite(x_pred)):  # diverged (never seen): restart from the observation
            x_pred, P = np.where(ok, z, 0.0), self.R.copy()
        self.x, self.P = x_pred, P
        return np.where(ok, x_pred, z)

    def _correct(self, x_pred, P, z, ok):
        """The Kalman update with the finite components ``ok`` of ``z``, and the innovation matching."""
        y = (z - x_pred)[ok]
        if ok[2]:
            y[int(np.sum(ok[:2]))] = math.remainder(float(z[2] - x_pred[2]), 2 * math.pi)
        Pi = P[:, ok]
        S = Pi[ok] + self.R[np.ix_(ok, ok)]
        K = np.linalg.solve(S, Pi.T).T
        x_new = x_pred + K @ y
        P = P - K @ Pi.T
        if ok[2]:  # the heading on the observation's branch (it is not wrapped)
            x_new[2] = z[2] - math.remainder(float(z[2] - x_new[2]), 2 * math.pi)
        tau = self.settings.adapt_steps
        if tau > 0:  # covariance matching: the process noise that explains the recent innovations
            a, c, q = 1.0 / tau, self._c[ok], self._q[ok]
            c = (1 - a) * c + a * y ** 2
            v = int(np.sum(ok[:3]))  # only the velocities: the pose follows them by kinematics, whatever the tyres
            q[v:] = np.maximum(np.diag(self.Q)[ok][v:], c[v:] - (np.diag(S)[v:] - q[v:]))
            self._c[ok], self._q[ok] = c, q
        return x_new, 0.5 * (P + P.T)


class FallMarginPlanner:
    """A planner that, while the friction estimate falls fast, plans on the estimate less its fall.

    Under observation noise LLA-MPC's drop detector stands down (its short window scatters) and
    the look-back's estimate lags a sudden drop: the planner's speeds stay those of the old
    friction into the next corner, where the car at the limit may spin. When
    the estimate passed to :meth:`reference` is more than ``threshold`` below its highest value
    of the last ``window`` steps, the drop is taken to go on: the reference is planned on
    ``mu - min(fall, cap)`` (never below half of ``mu``). Everything else is the wrapped planner's.
    Off by default (``fall_window = 0``): measured, it moves spins rather than removing them (see
    benchmarks/README.md, "spins after a friction drop").
    """

    def __init__(self, planner, window: int, threshold: float, cap: float):
        self.planner, self.threshold, self.cap = planner, float(threshold), float(cap)
        self._recent = deque(maxlen=int(window))
        self.active = False
        """Whether the last reference was planned on a lowered friction."""

    def reference(self, x, mu: float, *spread):
        """The wrapped planner's reference at ``mu``, or at ``mu`` less its fall while it falls fast."""
        self._recent.append(float(mu))
        fall = max(self._recent) - float(mu)
        self.active = fall > self.threshold
        if self.active:
            mu = max(float(mu) - min(fall, self.cap), 0.5 * float(mu))
        return self.planner.reference(x, mu, *spread)

    def reset(self) -> None:
        """Forget the recent estimates (and reset the wrapped planner)."""
        self._recent.clear()
        self.active = False
        self.planner.reset()

    def __getattr__(self, name):
        if name == "planner":  # not set yet (a copy being made): no recursion
            raise AttributeError(name)
        return getattr(self.planner, name)


def with_fall_margin(controller, settings: EstimatorSettings) -> None:
    """Give ``controller`` (a race with the estimator running) the friction-fall margin of ``settings``
    (:class:`FallMarginPlanner`; nothing when ``fall_window`` is 0 or it has no planner)."""
    planner = getattr(controller, "planner", None)
    if settings.fall_window > 0 and planner is not None:
        controller.planner = FallMarginPlanner(planner, settings.fall_window, settings.fall_threshold,
                                               settings.fall_cap)


def for_noisy_race(controller, settings: EstimatorSettings) -> None:
    """What a race with the estimator running (observation noise) changes in its controller: the
    friction-fall margin of ``settings`` (:func:`with_fall_margin`), the model friction during a drop
    detection (``model_detection``) and the controller's noise-only drop tests (its ``expect_noise()``,
    where it has one). Noise-free races are unchanged."""
    with_fall_margin(controller, settings)
    if settings.model_detection == "smoothed" and hasattr(controller, "model_holds_detection"):
        controller.model_holds_detection = False
    expect = getattr(controller, "expect_noise", None)
    if expect is not None:
        expect()


def noisy_mpc_tables(tables: dict, settings: EstimatorSettings, controller: str) -> dict:
    """The settings tables of a race with the estimator running: ``[mpc] rear_slip_max`` (and
    ``stability_from_stage``, unless the table sets it) from ``settings`` where the ``[mpc]`` table
    does not set ``rear_slip_max``, for the controllers whose model has a rear
    tyre (not APACRace's network). Noise-free races never come here: they are unchanged."""
    mpc = dict(tables.get("mpc", {}))
    if controller == "apacrace" or "rear_slip_max" in mpc or settings.rear_slip_max <= 0:
        return tables
    mpc["rear_slip_max"] = settings.rear_slip_max
    mpc.setdefault("stability_from_stage", settings.rear_slip_from_stage)
    return dict(tables, mpc=mpc)


def noisy_planner_tables(tables: dict, settings: EstimatorSettings) -> dict:
    """The settings tables of a race with the estimator running: ``[planner] path`` and (where set, > 0)
    ``max_slip``, ``path_hysteresis``, ``path_window`` and ``path_scaled_speeds`` from ``settings``, each
    unless the ``[planner]`` table sets it. Noise-free races never come here: they are unchanged."""
    planner = dict(tables.get("planner", {}))
    ours = {"path": settings.path, "max_slip": settings.max_slip, "path_hysteresis": settings.path_hysteresis,
            "path_window": settings.path_window, "path_scaled_speeds": settings.path_scaled_speeds}
    ours = {k: v for k, v in ours.items() if k not in planner and (k == "path" or v > 0)}
    if not ours:
        return tables
    return dict(tables, planner={**planner, **ours})


def build_estimator(settings: EstimatorSettings, state_noise, dt: float) -> StateEstimator | None:
    """The race's estimator, or ``None`` when it is off (:meth:`EstimatorSettings.enabled`).

    The filter assumes ``measurement_std``, else the race's ``state_noise``; ``mode = "on"`` with
    neither is refused (:class:`ConfigError`): a filter of exact observations would do nothing.
    """
    if not settings.enabled(state_noise):
        return None
    std = settings.measurement_std if settings.measurement_std is not None else state_noise
    if std is None:
        raise ConfigError("[estimator] mode = 'on' needs measurement_std (the race has no state_noise)")
    return StateEstimator(settings, std, dt)
