"""Extreme-learning-machine (ELM) tire model learned online: the APACRace baseline's learner.

APACRace (Kalaria, Lin, Dolan, ICRA 2024) keeps the bicycle equations and learns the tire and
resistance forces online. This module implements that learner as a *linear* regression, solved
exactly over a sliding window.

Model
-----
The dynamics are those of :func:`llampc.vehicle.dynamics.dynamic_bicycle` (same slip angles, same
``V_SLIP_MIN`` low-speed handling, same six equations) with three forces replaced by learned ones:

* front / rear lateral force: a single-hidden-layer network of the slip angle ``alpha`` [rad]
  with a FIXED random hidden layer and learned output weights ``w`` [N]::

      F(alpha) = sum_j w_j h_j(alpha),
      h_j(alpha) = phi(a_j (alpha / s - c_j)) - phi(a_j (-alpha / s - c_j))     (symmetric=True)
      h_j(alpha) = phi(a_j (alpha / s - c_j))                                    (symmetric=False)

  ``phi`` is ``tanh`` or the logistic sigmoid, ``s = slip_scale`` [rad] scales the input, the
  gains ``a_j`` and centres ``c_j`` are drawn once from a seeded ``numpy.random.Generator``.
  With ``symmetric=True`` (default) every feature is odd, so ``F(-alpha) = -F(alpha)`` and
  ``F(0) = 0`` hold by construction (a tire property; it halves the data needed, since a left
  and a right turn inform the same weights). The slip angle fed to the network is clipped to the
  range the data in the window covered (``p`` carries that range), so the MPC never exploits an
  extrapolated force;
* longitudinal force: ``Frx = (Cm1 - Cm2 vx) d - c0 tanh(vx / V_ROLL) - c2 vx |vx|`` with the
  motor part known and ``c0`` [N], ``c2`` [N s^2/m^2] learned. (For ``vx >= 0.2`` m/s this is
  exactly ``(Cm1 - Cm2 vx) d - (c0 + c2 vx^2)``; the smoothing is the plant's, so a car at rest
  stays at rest.)

Parameter vector (``n_p = 2 n_hidden + 6``)::

    p = [w_f (n_hidden), w_r (n_hidden), c0, c2, af_lo, af_hi, ar_lo, ar_hi]

The hidden layer is embedded as constants in :meth:`ELMTireModel.casadi_rhs`, so one CasADi NLP
with ``p`` as a parameter serves every trained state of the learner.

Training relation (why it is linear)
------------------------------------
Targets are the measured changes of ``[vx, vy, omega]`` over one step ``Ts`` (as in the reference
design). With the *midpoint* relation ``x_{k+1} - x_k = Ts f(x_mid, u_k)``, ``x_mid =
(x_k + x_{k+1}) / 2`` (second order, like the trapezoidal rule; ``relation="trapezoid"`` uses
``(f(x_k) + f(x_{k+1})) / 2`` instead), the slip angles, ``sin delta``, ``vy omega``, ... are
computed from *measured* states, and every equation becomes linear in ``theta_w = [w_f, w_r, c0,
c2]``. Each sample contributes three rows, scaled to newtons::

    m (Dvx/Ts - vy omega) - (Cm1 - Cm2 vx) d = -sin(delta) Ffy - c0 tanh(vx/V_ROLL) - c2 vx|vx|
    m (Dvy/Ts + vx omega)                    =  cos(delta) Ffy + Fry
    Iz Domega / (Ts lf)                      =  cos(delta) Ffy - (lr / lf) Fry

Solver: exact sliding window (not recursive least squares)
---------------------------------------------------------
The estimate is the ridge-regularised least-squares solution over the last ``window`` samples
(default 410 = 8.2 s), recomputed from the stored rows at every update: ``(A^T A + lambda I)
theta_w = A^T b`` by Cholesky. We prefer this to RLS with exponential forgetting because (i) with
poor excitation (a straight: slip ~ 0 for seconds) RLS with forgetting winds up its covariance in
the unexcited directions and then jumps when excitation returns, while the windowed ridge problem
stays well posed; (ii) it has no state that can drift through rounding (subtract-the-oldest
updates of the normal equations lose digits; recomputation from the buffer does not); (iii) it is
exactly the estimator the window describes, so its lag after a change of grip is the window's.
Cost: ``O(3 W n_w^2)`` per update (``n_w = 2 n_hidden + 2``), about a millisecond for the
defaults.

Friction estimate
-----------------
``mu_hat = (Df_hat + Dr_hat) / (m g)`` with ``D*_hat`` the peak of ``|F(alpha)|`` of the learned
(unclipped) curve over ``|alpha| <= a``; ``a = clip(max |alpha| seen so far, mu_slip_floor,
mu_slip_cap)`` per tire. The floor/cap (0.45, 0.6 rad) follow the APACRace reference code; for the
ORCA tires the Pacejka peaks lie at 1.45 rad (front) and 0.85 rad (rear), beyond what a car with
0.35 rad of steering normally reaches, so this peak is at best the force at ``a`` (about 86 % of
``Df`` and 95 % of ``Dr`` at 0.45 rad): the estimate is biased low by design of the method.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from ..errors import LlampcInputError
from ..settings import (
    from_mapping,
    in_range,
    integer,
    non_negative,
    one_of,
    positive,
    setting,
    validate,
)
from ..vehicle.dynamics import NUMPY_OPS, V_ROLL, V_SLIP_MIN, bicycle_rhs, casadi_ops
from ..vehicle.params import NU, NX, ORCA, VehicleParams, friction_coefficient

__all__ = ["ELMSettings", "ELMTireModel", "OnlineELM", "bicycle_rhs_from_forces"]


@dataclass(frozen=True)
class ELMSettings:
    """Settings of the ELM tire model and its online training (TOML table ``[apacrace.elm]``)."""

    n_hidden: int = setting(30, "hidden neurons per tire (front and rear each)", check=integer(1))
    activation: str = setting("tanh", "hidden activation: 'tanh' or 'sigmoid'",
                              check=one_of("tanh", "sigmoid"))
    symmetric: bool = setting(True, "odd features: F(-alpha) = -F(alpha), F(0) = 0 by construction")
    slip_scale: float = setting(0.5, "input scaling s of the slip angle [rad]", check=positive)
    gain_range: tuple[float, float] = setting((0.5, 3.0), "range of the hidden gains a_j [-], "
                                              "drawn uniformly")
    centre_range: float = setting(2.0, "hidden centres c_j drawn uniformly in [-c, c] "
                                  "(in units of slip_scale)", check=positive)
    seed: int = setting(0, "seed of the fixed random hidden layer")
    dt: float = setting(0.02, "sampling time Ts of the transitions [s]", check=positive)
    window: int = setting(410, "sliding window of training samples (410 = 8.2 s at 50 Hz)",
                          check=integer(1))
    min_samples: int = setting(12, "training starts once this many samples are stored",
                               check=integer(1))
    collect_time: float = setting(8.0, "data-collection phase [s]: the controller uses the "
                                  "kinematic model until this much data has arrived",
                                  check=non_negative)
    ridge: float = setting(1e-2, "Tikhonov weight lambda on the tire output weights "
                           "(rows are in N, so lambda is in N^2 per N^2 of weight)", check=positive)
    ridge_resistance: float = setting(1e-9, "Tikhonov weight on c0, c2 (well determined by the "
                                      "data; kept tiny)", check=positive)
    relation: str = setting("midpoint", "training relation: 'midpoint' or 'trapezoid'",
                            check=one_of("midpoint", "trapezoid"))
    v_min: float = setting(0.3, "transitions with vx below this are not used [m/s]",
                           check=non_negative)
    clip_floor: float = setting(0.05, "smallest half-width of the slip clip range [rad]",
                                check=non_negative)
    mu_slip_floor: float = setting(0.45, "mu: evaluate the learned curve up to at least this "
                                   "|alpha| [rad]", check=non_negative)
    mu_slip_cap: float = setting(0.6, "mu: and up to at most this |alpha| [rad]", check=positive)
    mu_grid: int = setting(121, "points of the grid on which the force peak is searched",
                           check=integer(1))
    mu0: float = setting(1.0, "mu reported before training", check=in_range(0, 5, lo_open=True))

    def __post_init__(self):
        validate(self)
        lo, hi = self.gain_range
        if not (0 < lo <= hi):
            raise LlampcInputError(f"ELMSettings.gain_range = {self.gain_range!r}: must be 0 < lo <= hi")
        if self.mu_slip_floor > self.mu_slip_cap:
            raise LlampcInputError("ELMSettings: mu_slip_floor must be <= mu_slip_cap")

    @classmethod
    def from_mapping(cls, mapping, where: str = "") -> "ELMSettings":
        return from_mapping(cls, mapping, where)


bicycle_rhs_from_forces = bicycle_rhs
"""The bicycle equations given the forces (:func:`llampc.vehicle.dynamics.bicycle_rhs`)."""


@dataclass(frozen=True, eq=False)
class ELMTireModel:
    """The fixed part of the learned model: random hidden layers and the vehicle constants.

    Pure functions of ``(x, u, p)``; the learned numbers live in ``p`` (see the module docstring
    for its layout). Build with :meth:`from_settings`.
    """

    gains: np.ndarray
    """Hidden gains ``a_j`` of the front (row 0) and rear (row 1) network, shape ``(2, n)``."""
    centres: np.ndarray
    """Hidden centres ``c_j`` (in units of ``slip_scale``), shape ``(2, n)``."""
    slip_scale: float
    activation: str
    symmetric: bool
    consts: np.ndarray = field(default_factory=lambda: ORCA.fixed)
    """``[lf, lr, m, Iz, Cm1, Cm2]``."""

    @classmethod
    def from_settings(cls, settings: ELMSettings | None = None,
                      params: VehicleParams | None = None) -> "ELMTireModel":
        """Draw the hidden layer from ``numpy.random.default_rng(settings.seed)``."""
        s = ELMSettings() if settings is None else settings
        rng = np.random.default_rng(s.seed)
        n = s.n_hidden
        gains = rng.uniform(*s.gain_range, size=(2, n))
        centres = rng.uniform(-s.centre_range, s.centre_range, size=(2, n))
        consts = (ORCA if params is None else params).fixed
        return cls(gains, centres, float(s.slip_scale), s.activation, bool(s.symmetric), consts)

    # -- sizes and layout ---------------------------------------------------------------------
    @property
    def n_hidden(self) -> int:
        return int(self.gains.shape[1])

    @property
    def n_w(self) -> int:
        """Number of linearly learned numbers ``[w_f, w_r, c0, c2]``."""
        return 2 * self.n_hidden + 2

    @property
    def n_p(self) -> int:
        """Length of the parameter vector ``p`` (``n_w`` plus four slip-range bounds)."""
        return self.n_w + 4

    def pack(self, w, ranges) -> np.ndarray:
        """``p`` from ``w = [w_f, w_r, c0, c2]`` ``(n_w,)`` and ``ranges = [af_lo, af_hi, ar_lo, ar_hi]``."""
        w = np.asarray(w, float)
        ranges = np.asarray(ranges, float)
        if w.shape != (self.n_w,) or ranges.shape != (4,):
            raise LlampcInputError(f"pack: need w ({self.n_w},) and ranges (4,), got {w.shape}, {ranges.shape}")
        return np.concatenate([w, ranges])

    # -- features -----------------------------------------------------------------------------
    def _phi(self, z, ops):
        if self.activation == "tanh":
            return ops.tanh(z)
        return 0.5 * (1.0 + ops.tanh(0.5 * z))  # logistic sigmoid, overflow-free

    def features(self, alpha, tire: int) -> np.ndarray:
        """Hidden-layer outputs ``h(alpha)`` of tire 0 (front) or 1 (rear), shape ``(..., n)``."""
        a = np.asarray(alpha, float)[..., None] / self.slip_scale
        g, c = self.gains[tire], self.centres[tire]
        h = self._phi(g * (a - c), NUMPY_OPS)
        if self.symmetric:
            h = h - self._phi(g * (-a - c), NUMPY_OPS)
        return h

    def _features_casadi(self, alpha, tire: int):
        import casadi as ca

        g, c = ca.DM(self.gains[tire]), ca.DM(self.centres[tire])
        a = alpha / self.slip_scale
        ops = casadi_ops()
        h = self._phi(g * (a - c), ops)
        if self.symmetric:
            h = h - self._phi(g * (-a - c), ops)
        return h

    def lateral_force(self, alpha, p, tire: int, clip: bool = False) -> np.ndarray:
        """Learned lateral force [N] of tire 0/1 at slip ``alpha`` ``(...)``; ``p`` ``(n_p,)``.

        With ``clip=True`` the slip is first clipped to the range carried in ``p`` (as the
        dynamics do).
        """
        p = np.asarray(p, float)
        n = self.n_hidden
        alpha = np.asarray(alpha, float)
        if clip:
            lo, hi = p[..., self.n_w + 2 * tire], p[..., self.n_w + 2 * tire + 1]
            alpha = np.minimum(np.maximum(alpha, lo), hi)
        w = p[..., tire * n:(tire + 1) * n]
        return np.sum(self.features(alpha, tire) * w, axis=-1)

    # -- dynamics -----------------------------------------------------------------------------
    def forces(self, x, u, p):
        """``(Frx, Ffy, Fry, alpha_f, alpha_r)`` of the learned model, numpy, batch ``(...)``.

        ``alpha_*`` are the unclipped slip angles; the forces use the clipped ones.
        """
        x, u, p = np.asarray(x, float), np.asarray(u, float), np.asarray(p, float)
        if x.shape[-1] != NX or u.shape[-1] != NU or p.shape[-1] != self.n_p:
            raise LlampcInputError(f"ELM model: need x (...,{NX}), u (...,{NU}), p (...,{self.n_p}); "
                                   f"got {x.shape}, {u.shape}, {p.shape}")
        af, ar = self.slip_angles(x, u)
        Ffy = self.lateral_force(af, p, 0, clip=True)
        Fry = self.lateral_force(ar, p, 1, clip=True)
        vx, d = x[..., 3], u[..., 0]
        Frx = self._frx(vx, d, p[..., self.n_w - 2], p[..., self.n_w - 1], NUMPY_OPS)
        return Frx, Ffy, Fry, af, ar

    def _frx(self, vx, d, c0, c2, ops):
        Cm1, Cm2 = self.consts[4], self.consts[5]
        return (Cm1 - Cm2 * vx) * d - c0 * ops.tanh(vx / V_ROLL) - c2 * vx * ops.fabs(vx)

    def slip_angles(self, x, u, ops=NUMPY_OPS):
        """Slip angles ``(alpha_f, alpha_r)`` [rad], exactly as ``dynamic_bicycle_forces``."""
        if isinstance(x, np.ndarray):
            vx, vy, omega, delta = x[..., 3], x[..., 4], x[..., 5], u[..., 1]
        else:
            vx, vy, omega, delta = x[3], x[4], x[5], u[1]
        lf, lr = self.consts[0], self.consts[1]
        vx_s = ops.fmax(vx, V_SLIP_MIN)
        steer = delta * ops.fmin(ops.fmax(vx / V_SLIP_MIN, 0.0), 1.0)
        return steer - ops.atan2(omega * lf + vy, vx_s), ops.atan2(omega * lr - vy, vx_s)

    def predict(self, x, u, p) -> np.ndarray:
        """``xdot (..., 6)`` of the learned model (numpy, batch-first, broadcasting)."""
        Frx, Ffy, Fry, _, _ = self.forces(x, u, p)
        return bicycle_rhs_from_forces(np.asarray(x, float), np.asarray(u, float), Frx, Ffy, Fry,
                                       self.consts, NUMPY_OPS)

    def casadi_rhs(self, x, u, p):
        """The same model symbolically: ``x`` (6,1), ``u`` (2,1), ``p`` (n_p,1) CasADi SX/MX."""
        import casadi as ca

        ops = casadi_ops()
        n, nw = self.n_hidden, self.n_w
        af, ar = self.slip_angles(x, u, ops)
        af = ca.fmin(ca.fmax(af, p[nw]), p[nw + 1])
        ar = ca.fmin(ca.fmax(ar, p[nw + 2]), p[nw + 3])
        Ffy = ca.dot(self._features_casadi(af, 0), p[0:n])
        Fry = ca.dot(self._features_casadi(ar, 1), p[n:2 * n])
        Frx = self._frx(x[3], u[0], p[nw - 2], p[nw - 1], ops)
        return bicycle_rhs_from_forces(x, u, Frx, Ffy, Fry, ca.DM(self.consts), ops)

    def casadi_function(self, name: str = "f_elm"):
        """``casadi.Function`` ``f(x[6], u[2], p[n_p]) -> xdot[6]`` (hidden layer embedded)."""
        import casadi as ca

        x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", self.n_p)
        return ca.Function(name, [x, u, p], [self.casadi_rhs(x, u, p)], ["x", "u", "p"], ["xdot"])

    # -- regression rows ----------------------------------------------------------------------
    def _rows_at(self, x, u):
        """Regressor rows ``(k, 3, n_w)`` and known parts ``(k, 3)`` of ``F_scaled(x) = R w + q``."""
        lf, lr, m, Iz, Cm1, Cm2 = self.consts
        af, ar = self.slip_angles(x, u)
        Hf, Hr = self.features(af, 0), self.features(ar, 1)
        vx, vy, om, d, delta = x[:, 3], x[:, 4], x[:, 5], u[:, 0], u[:, 1]
        k, n = x.shape[0], self.n_hidden
        R = np.zeros((k, 3, self.n_w))
        sd, cd = np.sin(delta)[:, None], np.cos(delta)[:, None]
        R[:, 0, :n] = -sd * Hf
        R[:, 0, 2 * n] = -np.tanh(vx / V_ROLL)
        R[:, 0, 2 * n + 1] = -vx * np.abs(vx)
        R[:, 1, :n] = cd * Hf
        R[:, 1, n:2 * n] = Hr
        R[:, 2, :n] = cd * Hf
        R[:, 2, n:2 * n] = -(lr / lf) * Hr
        q = np.stack([(Cm1 - Cm2 * vx) * d + m * vy * om, -m * vx * om, np.zeros(k)], axis=-1)
        return R, q, af, ar

    def regression_rows(self, x_prev, u_prev, x_next, dt: float, relation: str = "midpoint"):
        """Linear least-squares rows of transitions: ``A (k, 3, n_w)``, ``b (k, 3)`` [N].

        Also returns the slip angles ``(k, 2)`` at which the sample informs the curves.
        """
        x0, u, x1 = (np.atleast_2d(np.asarray(a, float)) for a in (x_prev, u_prev, x_next))
        lf, _, m, Iz = self.consts[:4]
        scale = np.array([m, m, Iz / lf])
        if relation == "midpoint":
            R, q, af, ar = self._rows_at(0.5 * (x0 + x1), u)
        elif relation == "trapezoid":
            R0, q0, af0, ar0 = self._rows_at(x0, u)
            R1, q1, af1, ar1 = self._rows_at(x1, u)
            R, q = 0.5 * (R0 + R1), 0.5 * (q0 + q1)
            af, ar = 0.5 * (af0 + af1), 0.5 * (ar0 + ar1)
        else:
            raise LlampcInputError(f"relation must be 'midpoint' or 'trapezoid', got {relation!r}")
        b = scale * (x1[:, 3:6] - x0[:, 3:6]) / dt - q
        return R, b, np.stack([af, ar], axis=-1)


class OnlineELM:
    """Online least-squares training of an :class:`ELMTireModel` over a sliding window.

    ``update(x_prev, u_prev, x_next)`` adds measured transitions (one ``(6,)``/``(2,)``/``(6,)``
    or a batch ``(k, 6)``/``(k, 2)``/``(k, 6)``) and re-solves once ``min_samples`` are stored;
    ``params_vector()`` gives the ``p`` of the current fit for :meth:`casadi_rhs` and
    :meth:`predict`.
    """

    def __init__(self, settings: ELMSettings | None = None, params: VehicleParams | None = None):
        self.settings = ELMSettings() if settings is None else settings
        self.model = ELMTireModel.from_settings(self.settings, params)
        self._m = float(self.model.consts[2])
        self.reset()

    def reset(self) -> None:
        """Forget all data and the fit (the hidden layer is kept)."""
        W = self.settings.window
        # ring buffers of the window (order is irrelevant to the least-squares sums)
        self._A = np.zeros((W, 3, self.model.n_w))
        self._b = np.zeros((W, 3))
        self._alpha = np.zeros((W, 2))
        self._count = 0  # samples stored so far (the window holds min(count, W))
        self._w = np.zeros(self.model.n_w)
        self._seen = np.zeros(2)  # max |alpha| ever seen (front, rear)
        self.n_updates = 0
        """Transitions offered to :meth:`update` (also those skipped at low speed)."""
        self.n_trained = 0
        """Number of solves done."""

    # -- API ----------------------------------------------------------------------------------
    @property
    def n_p(self) -> int:
        return self.model.n_p

    @property
    def n_samples(self) -> int:
        """Samples in the window now."""
        return min(self._count, self.settings.window)

    @property
    def trained(self) -> bool:
        return self.n_trained > 0

    @property
    def collecting(self) -> bool:
        """True during the data-collection phase (``collect_time`` not yet elapsed or untrained)."""
        n_collect = int(round(self.settings.collect_time / self.settings.dt))
        return (not self.trained) or self.n_updates < n_collect

    def update(self, x_prev, u_prev, x_next) -> bool:
        """Add transitions ``x_prev --u_prev--> x_next`` (over ``dt``); returns whether it re-solved."""
        x0 = np.asarray(x_prev, float)
        u = np.asarray(u_prev, float)
        x1 = np.asarray(x_next, float)
        if x0.shape[-1:] != (NX,) or x1.shape != x0.shape or u.shape[-1:] != (NU,) \
                or u.shape[:-1] != x0.shape[:-1] or x0.ndim > 2:
            raise LlampcInputError(f"OnlineELM.update: need x_prev, x_next (6,) or (k, 6) and u_prev "
                                   f"(2,) or (k, 2); got {x0.shape}, {u.shape}, {x1.shape}")
        x0, u, x1 = np.atleast_2d(x0), np.atleast_2d(u), np.atleast_2d(x1)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u)) and np.all(np.isfinite(x1))):
            raise LlampcInputError("OnlineELM.update: non-finite state or input")
        self.n_updates += x0.shape[0]
        keep = np.minimum(x0[:, 3], x1[:, 3]) >= self.settings.v_min
        if not np.any(keep):
            return False
        A, b, al = self.model.regression_rows(x0[keep], u[keep], x1[keep], self.settings.dt,
                                              self.settings.relation)
        W = self.settings.window
        if A.shape[0] > W:  # only the newest W can stay
            A, b, al = A[-W:], b[-W:], al[-W:]
        idx = (self._count + np.arange(A.shape[0])) % W
        self._A[idx], self._b[idx], self._alpha[idx] = A, b, al
        self._count += A.shape[0]
        self._seen = np.maximum(self._seen, np.max(np.abs(al), axis=0))
        if self.n_samples < self.settings.min_samples:
            return False
        self._solve()
        return True

    def _solve(self):
        n = self.n_samples
        A = self._A[:n].reshape(-1, self.model.n_w)
        b = self._b[:n].reshape(-1)
        Gm = A.T @ A
        reg = np.full(self.model.n_w, self.settings.ridge)
        reg[-2:] = self.settings.ridge_resistance
        Gm[np.diag_indices_from(Gm)] += reg
        self._w = cho_solve(cho_factor(Gm), A.T @ b)
        self.n_trained += 1

    def slip_range(self) -> np.ndarray:
        """Clip range ``[af_lo, af_hi, ar_lo, ar_hi]`` [rad]: the slip covered by the window."""
        fl = self.settings.clip_floor
        if self.n_samples == 0:
            return np.array([-fl, fl, -fl, fl])
        al = self._alpha[:self.n_samples]
        if self.model.symmetric:
            half = np.maximum(np.max(np.abs(al), axis=0), fl)
            return np.array([-half[0], half[0], -half[1], half[1]])
        lo = np.minimum(al.min(axis=0), -fl)
        hi = np.maximum(al.max(axis=0), fl)
        return np.array([lo[0], hi[0], lo[1], hi[1]])

    def params_vector(self) -> np.ndarray:
        """``p (n_p,)`` of the current fit: output weights, ``c0``, ``c2``, slip clip range."""
        return self.model.pack(self._w, self.slip_range())

    def predict(self, x, u) -> np.ndarray:
        """``xdot (..., 6)`` of the current learned model (numpy, batch)."""
        return self.model.predict(x, u, self.params_vector())

    def casadi_rhs(self, x, u, p):
        """Symbolic rhs ``f(x, u, p)`` (delegates to :meth:`ELMTireModel.casadi_rhs`)."""
        return self.model.casadi_rhs(x, u, p)

    def casadi_function(self, name: str = "f_elm"):
        return self.model.casadi_function(name)

    def peak_forces(self) -> tuple[float, float]:
        """``(Df_hat, Dr_hat)`` [N]: peak ``|F|`` of each learned curve over its mu slip range."""
        s = self.settings
        a = np.clip(self._seen, s.mu_slip_floor, s.mu_slip_cap)
        p = self.params_vector()
        out = []
        for tire in (0, 1):
            grid = np.linspace(-a[tire], a[tire], s.mu_grid)
            out.append(float(np.max(np.abs(self.model.lateral_force(grid, p, tire)))))
        return out[0], out[1]

    def mu_estimate(self) -> float:
        """``(Df_hat + Dr_hat) / (m g)``; ``settings.mu0`` before the first solve."""
        if not self.trained:
            return float(self.settings.mu0)
        Df, Dr = self.peak_forces()
        return float(friction_coefficient(Df, Dr, self._m))

    @property
    def weights(self) -> np.ndarray:
        """Current ``[w_f, w_r, c0, c2]`` (copy)."""
        return self._w.copy()
