"""Nonlinear MPC for reference-point tracking inside soft track boundaries.

One optimisation problem is built at construction; the model parameters ``p`` are parameters of
it, so switching between the nominal model and any bank model costs nothing.

Problem (stages ``k = 0..H``, ``Ts`` sampling period)::

    min   sum_{k=1..H} q_k ||p_k - ref_k||^2                        (q_H = q + q_terminal)
        + sum_{k=0..H-1} (u_k - u_{k-1})' R (u_k - u_{k-1})          (u_{-1} = previously applied input)
        + sum_{k=1..H} (w_slack2 s_k^2 + w_slack1 s_k)
    s.t.  x_0 = x0,  x_{k+1} = RK4(f(., ., p), x_k, u_k, Ts)
          u_min <= u_k <= u_max,  |delta_k - delta_{k-1}| <= delta_rate_max * Ts
          lo_k - s_k <= (p_k - c_k) . n_k <= hi_k + s_k,  s_k >= 0   (k = 1..H)

where ``p_k = x_k[0:2]`` is the predicted position. The cost is quadratic in the decision
variables, so its Gauss-Newton Hessian is exact and constant; only the dynamics are linearised.

Decision variables are laid out for the structure-exploiting QP solver HPIPM, all constraints
stage-wise (``w = [z_0, v_0, z_1, ..., v_{H-1}, z_H]``): stage states ``z_k = [x_k (6), u_{k-1} (2)]``,
stage controls ``v_k = [du_k (2), s_{k+1} (1)]`` with ``u_k = u_{k-1} + du_k``,
``z_{k+1} = [f(x_k, u_k), u_k]``. Input bounds are boxes on ``z_{k+1}``, the steering-rate bound a
box on ``du_k``; the boundary of stage ``k+1`` is written through the dynamics,
``(f(x_k, u_k)_{xy} - c) . n``, which inside the QP is the same row as on ``z_{k+1}`` (same
linearisation) but belongs to stage ``k``. 8 states, 3 controls, 2 general constraints per stage
(2 more for each soft stability bound, :attr:`MPCSettings.yaw_ratio_max` and
:attr:`MPCSettings.rear_slip_max`, on the same slack).
(The earlier 9-state layout and the qrqp/osqp/daqp QP solvers are gone from the library: git
history keeps them for A/B runs, ``benchmarks/README.md`` their figures.)

Solvers (:attr:`MPCSettings.solver`):

* ``"rti"``: real-time iteration, one Gauss-Newton SQP step per call: one CasADi function builds
  the QP (linearisation at the shifted previous solution) and HPIPM (``casadi.conic``) solves it,
  its interior point started from that shifted solution (:attr:`MPCSettings.hpipm_warm_start`);
  both run on preallocated numpy buffers (``casadi.Function.buffer``: no numpy <-> DM conversion)
  with the same results as CasADi's ``call``. The first step, and the one after a failure, starts
  from a forward simulation instead. ``benchmarks/README.md`` has the figures and what else was
  tried. With :attr:`MPCSettings.rti_max_iter` > 1 (adaptive RTI, the default: up to 3 steps) further steps
  follow in the same sample, each re-linearised at the last solution with the QP builder at any
  ``w`` (JIT-compiled like the first) and HPIPM warm-started from it, while the last step moved
  more than :attr:`MPCSettings.rti_reiterate_tol`; full steps can cycle between two plans where the
  linearisation is poor (the steering then chatters at its rate bound), so
  :attr:`MPCSettings.rti_step` can halve them or line-search them (benchmarks/README.md,
  "Adaptive real-time iteration");
* ``"sqp"``: the same step iterated until the step is below :attr:`MPCSettings.sqp_tol`;
* ``"ipopt"``: reference path, IPOPT with the exact Hessian, converged.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError, LlampcInputError
from ..jit import JIT_CFLAGS, jit_compile  # noqa: F401 (JIT_CFLAGS re-exported)
from ..planning.reference import Boundary  # noqa: F401 (the corridor type, re-exported)
from ..settings import integer, non_negative, one_of, positive, setting, validate
from ..vehicle import NU, NX, ORCA_LIMITS, InputLimits
from .models import PredictionModel


def ca_norm_inf(v) -> float:
    import casadi as ca

    return float(ca.norm_inf(v))


def friction_scaled(nominal, theta) -> np.ndarray:
    """``nominal`` (8,) scaled to the friction of ``theta`` (8,): ``Df, Dr x f`` and ``Bf, Br / f`` with
    ``f = (Df + Dr) / (Df + Dr)_nominal`` (:attr:`MPCSettings.friction_scaled`)."""
    if nominal is None or np.shape(nominal) != (8,) or np.shape(theta) != (8,):
        raise LlampcInputError("[mpc] friction_scaled needs a model with 8 parameters theta and a p_nominal")
    f = (theta[4] + theta[5]) / (nominal[4] + nominal[5])
    out = np.array(nominal, float)
    out[[0, 1]] /= f
    out[[4, 5]] *= f
    return out


NZ = NX + NU
"""Stage state ``z = [x (6), u_prev (2)]``."""
NV = NU + 1
"""Stage control ``v = [du (2), next slack (1)]``."""


@dataclass(frozen=True)
class MPCSettings:
    """Settings of :class:`NMPC` (TOML table ``[mpc]``)."""

    horizon: int = setting(20, "prediction horizon H [steps]", check=positive)
    Ts: float = setting(0.02, "sampling period [s]", check=positive)
    q: float = setting(2000.0, "weight of the position error ||p_k - ref_k||^2, k = 1..H [1/m^2]",
                       check=positive)
    q_terminal: float = setting(2000.0, "extra weight on the last position error ||p_H - ref_H||^2 "
                                "[1/m^2]", check=non_negative)
    r_d: float = setting(5e-3, "weight of the duty-cycle increment (d_k - d_{k-1})^2 [-]", check=non_negative)
    r_delta: float = setting(0.3, "weight of the steering increment (delta_k - delta_{k-1})^2 [1/rad^2]",
                             check=non_negative)
    r_delta_friction: float = setting(0.0, "exponent e of a friction-following steering-increment weight: r_delta "
                                      "x f^e with f = (Df + Dr) / (Df + Dr)_nominal of the model p predicted with, "
                                      "so the weight keeps its balance with the position error in the slow corners "
                                      "of a low-grip lap (a steering error's position cost falls like v^4 ~ f^2 "
                                      "there; see benchmarks/README.md). 'rti'/'sqp' only (it scales the QP's "
                                      "constant Hessian); needs a model with 8 parameters and a p_nominal. 0 = off "
                                      "(the default)", check=non_negative)
    w_slack2: float = setting(1e5, "quadratic penalty on the boundary slack s_k^2 [1/m^2]", check=positive)
    w_slack1: float = setting(1e3, "linear penalty on the boundary slack s_k [1/m]", check=non_negative)
    solver: str = setting("rti", "'rti' (one Gauss-Newton SQP step, HPIPM), 'sqp' (iterated to "
                          "convergence), 'ipopt' (exact Hessian, converged)", check=one_of("rti", "sqp", "ipopt"))
    hpipm_mode: str = setting("speed_abs", "HPIPM mode for 'rti'/'sqp'", check=one_of(
        "speed_abs", "speed", "balance", "robust"))
    lm_reg: float = setting(1e-3, "Levenberg-Marquardt weight eps ||w - w_lin||^2 / 2 added to each QP "
                            "(damps steps in unweighted states; does not move converged solutions)",
                            check=non_negative)
    hpipm_warm_start: bool = setting(True, "'rti' only: start HPIPM's interior point from the shifted "
                                     "previous solution (primal warm start: fewer iterations, see "
                                     "benchmarks/README.md); 'sqp' always starts its QPs cold (accurate "
                                     "at convergence)")
    hpipm_iter_max: int = setting(100, "most HPIPM interior-point iterations per QP", check=positive)
    hpipm_tol: float = setting(1e-5, "'rti' only: HPIPM exit tolerance on all residuals (stationarity, "
                               "equality, inequality, complementarity); 0 = HPIPM's defaults for the mode. "
                               "1e-5 saves iterations and leaves the race unchanged, 1e-4 made QPs fail "
                               "(see benchmarks/README.md); 'sqp' solves its QPs to HPIPM's default "
                               "accuracy", check=non_negative)
    hpipm_mu0: float = setting(0.0, "HPIPM initial barrier parameter (0 = HPIPM's default for the mode)",
                               check=non_negative)
    rti_max_iter: int = setting(3, "'rti' only: most Gauss-Newton steps per sample. Steps after the first are "
                                "re-linearised at the last step's solution and warm-started from it (their "
                                "length: rti_step); a failed one keeps the last solution. 1 = the classic "
                                "real-time iteration", check=positive)
    rti_reiterate_tol: float = setting(0.05, "'rti' with rti_max_iter > 1: take a further step only while the "
                                       "last one moved more than this (see rti_reiterate_on); 0 = always "
                                       "take rti_max_iter steps", check=non_negative)
    rti_reiterate_on: str = setting("u0", "what rti_reiterate_tol measures of the last step: 'u0' = max "
                                    "|change| of the applied input u_0 (duty cycle, steering [rad]), 'step' "
                                    "= the step's inf-norm over all decision variables (scaled units)",
                                    check=one_of("u0", "step"))
    rti_step: str = setting("half", "'rti' with rti_max_iter > 1: the steps after the first: 'full' (no line "
                            "search), 'half' (half the step) or 'merit' (the 'sqp' line search on the L1 merit)",
                            check=one_of("full", "half", "merit"))
    sqp_max_iter: int = setting(50, "most SQP iterations for solver 'sqp'", check=positive)
    sqp_tol: float = setting(1e-6, "'sqp' stops when max |w_new - w| <= sqp_tol (scaled units)", check=positive)
    sqp_merit_mu: float = setting(1e3, "weight of the constraint violation in the L1 merit function "
                                  "of the 'sqp' line search", check=positive)
    ipopt_max_iter: int = setting(200, "most IPOPT iterations for solver 'ipopt'", check=positive)
    ipopt_tol: float = setting(1e-8, "IPOPT convergence tolerance", check=positive)
    jit: bool = setting(True, "'rti' only: compile the QP builder to C (CasADi codegen + the system C "
                        "compiler, -O1) and load it (a faster QP build, see benchmarks/README.md); the "
                        "library is cached under the plan cache folder, keyed by a hash of the C source, "
                        "so only the first run pays the compile; falls back to the interpreted function "
                        "when no compiler is found or compiling fails")
    jit_background: bool = setting(True, "compile the QP builder on a background thread when it is not "
                                   "cached (the interpreted builder, same results bit for bit, runs "
                                   "until it is ready, so a first run's setup stays short); false: "
                                   "compile before the constructor returns")
    friction_scaled: bool = setting(False, "predict with the model's nominal parameters scaled to the friction "
                                    "of the given ones (f = (Df + Dr) / nominal: Df, Dr x f, Bf, Br / f, the "
                                    "tyre's cornering stiffness kept; the Oracle's rule of the commonroad-mb "
                                    "plant) instead of the given parameters themselves: a bank whose selected "
                                    "tyre shape the plant does not follow then sets the friction only")

    yaw_ratio_max: float = setting(0.0, "soft bound on the predicted yaw rate, scale-free: |omega vx| <= "
                                   "yaw_ratio_max (Df + Dr) / m at stages 1..H, a bound on the lateral "
                                   "acceleration omega vx by the peak tyre forces of the model p predicted "
                                   "with, so it follows the friction estimate; its excess is penalised through "
                                   "the boundary slack s_k (two more rows per stage). 0 = off (the default: "
                                   "the problem is unchanged); needs a vehicle-structure model", check=non_negative)
    rear_slip_max: float = setting(0.0, "soft bound on the predicted rear slip angle, scale-free: |alpha_r| <= "
                                   "rear_slip_max x the rear tyre's peak slip tan(pi / (2 Cr)) / Br of the "
                                   "model p at stages 1..H (none for Cr <= 1: no peak), through the boundary slack "
                                   "like yaw_ratio_max. 0 = off (the default); needs a vehicle-structure model", check=non_negative)
    stability_from_stage: int = setting(1, "yaw_ratio_max, rear_slip_max: the first stage k the bounds hold at "
                                        "(stages k..H; 1 = every predicted stage): a later one bounds only where "
                                        "the plan ends, a recoverable end of the plan rather than a bound on "
                                        "the drift now; above the horizon H: stage H", check=integer(1))
    stability_scale: float = setting(0.05, "yaw_ratio_max, rear_slip_max: metres of boundary slack per unit "
                                     "of excess of the ratio |omega vx| m / (Df + Dr), or of |alpha_r| over "
                                     "the peak slip, over its bound (how soft the bounds are against "
                                     "w_slack1, w_slack2) [m]", check=positive)

    removed_keys = {
        "qp_layout": "the QP has one stage layout, 'increments' (the 'stacked' layout is in git history "
                     "for A/B runs)",
        "qp_solver": "HPIPM is the only QP solver of 'rti'/'sqp' (qrqp, osqp and daqp are in git history "
                     "for A/B runs)",
    }
    """Keys the ``[mpc]`` table had once: :func:`~llampc.settings.from_mapping` says why they are gone."""

    def __post_init__(self):
        validate(self)
        if self.r_delta_friction > 0 and self.solver == "ipopt":
            raise ConfigError("[mpc] r_delta_friction works on the Gauss-Newton QP's Hessian: use solver 'rti' "
                              "or 'sqp', not 'ipopt'")


@dataclass(frozen=True)
class MPCResult:
    """Outcome of one :meth:`NMPC.solve`. Apply ``u[0]``.

    ``u`` (H, 2) planned inputs; ``x`` (H+1, 6) predicted states (``x[0]`` = the measured state;
    NaN for a ``"brake"`` fallback); ``cost`` the objective of the returned plan (NaN on a
    fallback); ``iterations`` SQP / IPOPT iterations; ``solve_time_s`` wall time of the call [s];
    ``fallback`` ``"none"`` | ``"shifted"`` (the previous plan shifted) | ``"brake"``.
    """

    success: bool
    status: str
    cost: float
    u: np.ndarray
    x: np.ndarray
    iterations: int
    solve_time_s: float
    fallback: str = "none"
    slack: np.ndarray | None = None
    """Boundary slacks ``s_k`` (H,) [m] of stages 1..H (None on a fallback)."""


# -- the problem ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Problem:
    """The NMPC's problem in the stage layout (module docstring), as CasADi SX expressions.

    What the Gauss-Newton ('rti'/'sqp') and the IPOPT setups of :class:`NMPC` start from; built by
    :func:`build_problem`."""

    w: Any
    """Decision variables ``[z_0, v_0, ..., v_{H-1}, z_H]`` (nw,)."""
    P: Any
    """Parameters ``[ref (2H), c (2H), n (2H), lo (H), hi (H), p (n_p)]`` (see :meth:`NMPC._pack`)."""
    xu: Any
    """``[x0, u_prev]`` (8,): fixes ``z_0``."""
    w_prev: Any
    """The previous solution (nw,), input of the shifted warm start."""
    J: Any
    """Objective."""
    g: Any
    """Constraints, stage by stage: dynamics (8 rows, equalities), boundary (2 rows)."""
    lbg: Any
    ubg: Any
    lbx: Any
    """Variable bounds (``z_0 = xu``)."""
    ubx: Any
    w_shift: Any
    """Warm start from ``w_prev``: stage 0 dropped, the last stage predicted with its input held."""
    w_init: Any
    """Warm start from a forward simulation holding ``u_prev`` (clipped to the bounds)."""
    ng_stage: list
    """General constraints per stage (HPIPM's ``ng``)."""
    q_stage: list
    """Weights ``q_k`` of the position error, ``k = 0..H`` (``q_0`` unused)."""

    @property
    def nw(self) -> int:
        return int(self.w.shape[0])


def stage_slices(H: int) -> tuple[list[slice], list[slice]]:
    """Where ``z_k`` (k = 0..H) and ``v_k`` (k = 0..H-1) sit in ``w``."""
    n = NZ + NV
    return ([slice(k * n, k * n + NZ) for k in range(H + 1)],
            [slice(k * n + NZ, (k + 1) * n) for k in range(H)])


def _steer_increment_hessian(Hs, H: int, r_delta: float) -> np.ndarray:
    """The steering increments' part ``2 r_delta`` of the objective's Hessian ``Hs`` (a DM), as an
    array of ``Hs``'s nonzeros (``[mpc] r_delta_friction`` scales it)."""
    import casadi as ca

    part = ca.DM(Hs.sparsity(), 0.0)
    for sl in stage_slices(H)[1]:
        j = sl.start + 1                      # v_k = [dd, ddelta, slack]: the steering increment
        part[j, j] = 2.0 * r_delta
    if part.nnz() != Hs.nnz():                # the entry was no structural nonzero (r_delta = lm_reg = 0)
        raise LlampcInputError("[mpc] r_delta_friction needs r_delta > 0 or lm_reg > 0")
    return np.asarray(part.nonzeros(), float)


def build_problem(model: PredictionModel, s: MPCSettings, limits: InputLimits) -> Problem:
    """The problem of the module docstring for ``model``, settings ``s`` and input ``limits``."""
    import casadi as ca

    H = s.horizon
    zi, vi = stage_slices(H)
    w = ca.SX.sym("w", NZ * (H + 1) + NV * H)
    P = ca.SX.sym("P", 8 * H + model.n_p)       # ref(2H) c(2H) n(2H) lo(H) hi(H) p(n_p)
    xu = ca.SX.sym("xu", NX + NU)               # [x0, u_prev]
    Z = [w[sl] for sl in zi]
    V = [w[sl] for sl in vi]
    q_stage = [s.q + (s.q_terminal if k == H else 0.0) for k in range(H + 1)]
    J = _objective(s, Z, V, ca.reshape(P[0:2 * H], 2, H), q_stage)
    rows = _stability_rows(model, s)
    g, lbg, ubg = _constraints(model, s.Ts, Z, V, P, rows)
    lbx, ubx = _variable_bounds(H, limits, s.Ts, xu)
    w_prev = ca.SX.sym("w_prev", w.shape[0])
    w_shift, w_init = _warm_starts(model, s.Ts, limits, w_prev, xu, P[8 * H:], H)
    ng = 2 + (0 if rows is None else rows.n)
    return Problem(w, P, xu, w_prev, J, g, lbg, ubg, lbx, ubx, w_shift, w_init, [ng] * H + [0], q_stage)


class _StabilityRows:
    """The soft bounds of :attr:`MPCSettings.yaw_ratio_max` and :attr:`MPCSettings.rear_slip_max`
    on one stage's state ``x``: ``rows(x, p, sk) -> (g, lb, ub)``, for each bound ``L r - s <= L k``
    and ``L r + s >= -L k`` (``r`` the bounded ratio, ``L`` = :attr:`MPCSettings.stability_scale`),
    at the stages from :attr:`MPCSettings.stability_from_stage` on (earlier stages: the same rows, unbounded).
    They bound the yaw overshoot and rear slide of a flick at the limit (the spins under
    observation noise: benchmarks/README.md, "The flick of ETHZMobil under noise")."""

    def __init__(self, model: PredictionModel, s: MPCSettings):
        if model.consts is None or model.n_p != 8:
            raise LlampcInputError("[mpc] yaw_ratio_max and rear_slip_max need a vehicle-structure model "
                                   f"(8 parameters theta and its constants), got model {model.name!r}")
        self.lr, self.m = float(model.consts[1]), float(model.consts[2])
        self.yaw, self.slip, self.L = s.yaw_ratio_max, s.rear_slip_max, s.stability_scale
        self.n = 2 * (int(self.yaw > 0) + int(self.slip > 0))
        self.first = min(s.stability_from_stage, s.horizon)

    def __call__(self, x, p, sk, stage: int = 1):
        import casadi as ca

        ratios = []
        if self.yaw > 0:
            ratios.append((x[5] * x[3] * self.m / (p[4] + p[5]), self.yaw))
        if self.slip > 0:
            alpha_r = ca.atan2(x[5] * self.lr - x[4], ca.fmax(x[3], 0.1))
            # a curve with Cr <= 1 has no peak (a wide bank's prior holds such models): no bound
            per_peak = ca.if_else(p[3] > 1, p[1] / ca.tan(ca.pi / (2 * p[3])), 0)
            ratios.append((alpha_r * per_peak, self.slip))
        g, lb, ub = [], [], []
        for r, k in ratios:
            bound = self.L * k if stage >= self.first else ca.inf  # a stage before the first: a free row
            g += [self.L * r - sk, self.L * r + sk]
            lb += [-ca.inf, -bound]
            ub += [bound, ca.inf]
        return ca.vertcat(*g), ca.vertcat(*lb), ca.vertcat(*ub)


def _stability_rows(model: PredictionModel, s: MPCSettings):
    """The :class:`_StabilityRows` of ``s``, or None when both bounds are off."""
    return _StabilityRows(model, s) if s.yaw_ratio_max > 0 or s.rear_slip_max > 0 else None


def _objective(s: MPCSettings, Z, V, ref, q_stage):
    """Position error of stages 1..H, then input increments and slacks of stages 0..H-1."""
    import casadi as ca

    H = len(V)
    R = ca.diag(ca.DM([s.r_d, s.r_delta]))
    J = 0
    for k in range(1, H + 1):
        e = Z[k][0:2] - ref[:, k - 1]
        J += q_stage[k] * ca.dot(e, e)
    for k in range(H):
        du, sk = V[k][0:NU], V[k][NU]
        J += ca.mtimes([du.T, R, du]) + s.w_slack2 * sk ** 2 + s.w_slack1 * sk
    return J


def _constraints(model: PredictionModel, Ts: float, Z, V, P, yaw_rows=None):
    """``(g, lbg, ubg)``, stage-wise: ``z_{k+1} = [f(x_k, u_k), u_k]``, then the boundary of
    ``p_{k+1}`` through the dynamics (inside the QP the same row as on ``z_{k+1}``, the QP's
    dynamics being the same linearisation, but stage-wise), then ``yaw_rows`` (if any, see
    :class:`_StabilityRows`) of ``x_{k+1}``."""
    import casadi as ca

    H = len(V)
    cc = ca.reshape(P[2 * H:4 * H], 2, H)
    nn = ca.reshape(P[4 * H:6 * H], 2, H)
    lo, hi, p = P[6 * H:7 * H], P[7 * H:8 * H], P[8 * H:]
    g, lbg, ubg = [], [], []
    for k in range(H):
        du, sk = V[k][0:NU], V[k][NU]
        uk = Z[k][NX:] + du
        xnext = model.discrete(Z[k][0:NX], uk, p, Ts)
        g.append(ca.vertcat(xnext, uk) - Z[k + 1])
        lbg.append(ca.DM.zeros(NZ))
        ubg.append(ca.DM.zeros(NZ))
        proj = ca.dot(xnext[0:2] - cc[:, k], nn[:, k])     # lo - s <= (p - c) . n <= hi + s
        g.append(ca.vertcat(proj + sk, proj - sk))
        lbg.append(ca.vertcat(lo[k], -ca.inf))
        ubg.append(ca.vertcat(ca.inf, hi[k]))
        if yaw_rows is not None:
            for lst, row in zip((g, lbg, ubg), yaw_rows(xnext, p, sk, k + 1), strict=True):
                lst.append(row)
    return ca.vertcat(*g), ca.vertcat(*lbg), ca.vertcat(*ubg)


def _variable_bounds(H: int, limits: InputLimits, Ts: float, xu):
    """``(lbx, ubx)``: ``z_0 = xu``, the steering rate and ``s >= 0`` on ``v_k``, the input box on
    ``z_{k+1}``."""
    import casadi as ca

    zi, vi = stage_slices(H)
    rate = limits.delta_rate_max * Ts
    lbx = np.full(zi[H].stop, -np.inf)
    ubx = np.full(zi[H].stop, np.inf)
    for k in range(H):
        lbx[vi[k]] = [-np.inf, -rate, 0.0]
        ubx[vi[k]] = [np.inf, rate, np.inf]
        lbx[zi[k + 1].start + NX:zi[k + 1].stop] = limits.lower
        ubx[zi[k + 1].start + NX:zi[k + 1].stop] = limits.upper
    return ca.vertcat(xu, ca.DM(lbx[NZ:])), ca.vertcat(xu, ca.DM(ubx[NZ:]))


def _warm_starts(model: PredictionModel, Ts: float, limits: InputLimits, wp, xu, p, H: int):
    """``(w_shift, w_init)``: ``wp`` shifted by one stage (``z_0`` <- measured, ``v_0..v_{H-2}`` <-
    ``v_1..v_{H-1}``, the last stage predicted with its input held), and a forward simulation
    holding ``u_prev`` clipped to the input box."""
    import casadi as ca

    zi, vi = stage_slices(H)
    zl, vl = wp[zi[H]], wp[vi[H - 1]]
    u_last = zl[NX:]
    v_last = ca.vertcat(0.0, 0.0, vl[NU])
    w_shift = ca.vertcat(xu, wp[vi[1].start:zi[H].stop], v_last,
                         model.discrete(zl[0:NX], u_last, p, Ts), u_last)
    u_hold = ca.fmin(ca.fmax(xu[NX:], ca.DM(limits.lower)), ca.DM(limits.upper))
    parts, xs = [xu], xu[0:NX]
    for k in range(H):
        parts.append(ca.vertcat(u_hold - xu[NX:], 0.0) if k == 0 else ca.DM.zeros(NV))
        xs = model.discrete(xs, u_hold, p, Ts)
        parts.append(ca.vertcat(xs, u_hold))
    return w_shift, ca.vertcat(*parts)


# -- the controller ------------------------------------------------------------------------------
class NMPC:
    """Nonlinear MPC with one solver built at construction; ``p`` is a parameter of it.

    ``NMPC(settings, model, limits).solve(x0, u_prev, ref_xy, boundary, p) -> MPCResult``.
    Solver failures never raise: they return a fallback and are counted in :attr:`failures`.
    """

    def __init__(self, settings: MPCSettings | None = None, model: PredictionModel | None = None,
                 limits: InputLimits = ORCA_LIMITS):
        import casadi as ca

        self.settings = s = settings or MPCSettings()
        self.model = model or PredictionModel.from_structure("dynamic")
        self.limits = limits
        self.failures = 0
        self.qp_retries = 0
        """How often the fast QP solve failed and HPIPM's robust mode was tried."""
        self.rti_extra_failures = 0
        """How often a Gauss-Newton step after the first ('rti', ``rti_max_iter > 1``) failed and the
        last step's solution was kept."""
        self.qp_iterations = 0
        """Interior-point iterations of the last QP solve ('rti'/'sqp'; 0 before; 'rti' with
        ``rti_max_iter > 1``: of all the QPs of the last call)."""
        self.jit_status = "off"
        """'off' | 'compiling' (on the JIT thread; interpreted until then) | 'compiled' | 'cached'
        (the QP builder runs compiled) | why it fell back to the interpreted builder."""
        self._jit_job = None                     # a background compile of the QP builder, if any
        self.H = s.horizon
        self.n_p = self.model.n_p
        self._prev_w = None                       # last accepted solution (warm start)
        self._plan: tuple[np.ndarray, np.ndarray] | None = None  # (u, x) of the last success
        self._plan_offset = 0                    # how many steps the plan has been shifted by
        if s.r_delta_friction > 0 and (self.n_p != 8 or self.model.p_nominal is None):
            raise LlampcInputError("[mpc] r_delta_friction needs a model with 8 parameters theta and a p_nominal")
        pb = build_problem(self.model, s, limits)
        self.nw, self.ng = pb.nw, int(pb.g.shape[0])
        self._f_J = ca.Function("J", [pb.w, pb.P], [pb.J])
        self._fb_J = None                         # its buffer (NMPC._objective), bound at the first use
        if s.solver == "ipopt":
            self._setup_ipopt(pb)
        else:
            self._setup_gauss_newton(pb)

    def _setup_ipopt(self, pb: Problem) -> None:
        """The reference path: IPOPT on the NLP, warm-started like the QPs."""
        import casadi as ca

        s = self.settings
        self._f_shift = ca.Function("w_shift", [pb.w_prev, pb.xu, pb.P], [pb.w_shift])
        self._f_init = ca.Function("w_init", [pb.xu, pb.P], [pb.w_init])
        opts = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "max_iter": s.ipopt_max_iter,
                                                 "tol": s.ipopt_tol, "bound_relax_factor": 0.0}}
        self._nlp = ca.nlpsol("nlp", "ipopt", {"x": pb.w, "p": pb.P, "f": pb.J, "g": pb.g}, opts)
        self._bounds = ca.Function("bounds", [pb.xu, pb.P], [pb.lbx, pb.ubx, pb.lbg, pb.ubg])

    def _setup_gauss_newton(self, pb: Problem) -> None:
        """'rti'/'sqp': the QP builders (at the shifted solution, the forward simulation, any ``w``),
        the constant Hessian, HPIPM (fast and robust), the L1 merit of the line search, the JIT."""
        import casadi as ca

        s, w, xu, P = self.settings, pb.w, pb.xu, pb.P
        Hs = ca.hessian(pb.J, w)[0]
        Hdm = ca.DM(ca.evalf(ca.substitute(Hs, ca.vertcat(w, P), ca.DM.zeros(w.shape[0] + P.shape[0]))))
        g_lin = ca.substitute(ca.gradient(pb.J, w), w, ca.DM.zeros(self.nw))   # J = w'Hw/2 + g_lin'w + c
        A = ca.jacobian(pb.g, w)
        off = pb.g - ca.mtimes(A, w)                  # g(w) ~ A w + off near the linearisation point
        eps = s.lm_reg                                 # Levenberg-Marquardt term eps ||w - wbar||^2 / 2
        qp_out = [ca.densify(g_lin - eps * w), A, ca.densify(pb.lbg - off), ca.densify(pb.ubg - off),
                  ca.densify(pb.lbx), ca.densify(pb.ubx)]
        self._qp_iter = ca.Function("qp_data", [w, xu, P], qp_out)
        ws = self._qp_iter(pb.w_shift, xu, P)
        wi = self._qp_iter(pb.w_init, xu, P)
        self._qp_shift = ca.Function("qp_shift", [pb.w_prev, xu, P], [ca.densify(pb.w_shift), *ws])
        self._qp_init = ca.Function("qp_init", [xu, P], [ca.densify(pb.w_init), *wi])
        viol = ca.sum1(ca.fmax(pb.lbg - pb.g, 0) + ca.fmax(pb.g - pb.ubg, 0))
        self._merit = ca.Function("merit", [w, P], [pb.J + s.sqp_merit_mu * viol])
        self._H = Hdm + eps * ca.DM.eye(self.nw)
        self._h0 = np.asarray(self._H.nonzeros(), float)
        self._h_steer = None if s.r_delta_friction <= 0 else _steer_increment_hessian(self._H, s.horizon, s.r_delta)
        self._h_buf = None      # the warm RTI step's Hessian array (bound by _bind_rti_buffers)
        self._h_factor = 1.0    # r_delta_friction: the weight factor the Hessian holds now
        self._steer_idx = np.array([sl.start + 1 for sl in stage_slices(s.horizon)[1]])   # the ddelta_k in w
        qp = {"h": self._H.sparsity(), "a": A.sparsity()}
        self._conic = self._make_conic("qp", qp, pb.ng_stage, robust=False)
        # same QP, HPIPM's robust mode: retried once when the fast solve fails
        self._conic_robust = self._make_conic("qp_robust", qp, pb.ng_stage, robust=True)
        self._lam0 = [ca.DM.zeros(self.nw), ca.DM.zeros(self.ng), ca.DM(), ca.DM()]
        self._qk = np.repeat(np.asarray(pb.q_stage[1:], float), 2)   # weights of |ref_k|^2 in the constant
        self._in_shift = None   # numpy buffers, bound at the first warm-started RTI step
        self._next_qp = None    # a fresh QP-solver buffer made by prepare() for the next solve
        self._jit_iter_job = None               # a compile of the builder at any w ('rti' extra steps)
        self._fb_iter = None                    # its buffer, bound at the first extra warm step
        # the adaptive RTI builds its first QP as its further ones: the shifted warm start (a small
        # function), then the builder at any w, so every step of a sample runs one builder's code, warm
        # in the cache (the same QP solutions; see benchmarks/README.md, "Step time")
        self._split = s.solver == "rti" and s.rti_max_iter > 1
        self._w_shift = ca.Function("w_shift", [pb.w_prev, xu, P], [ca.densify(pb.w_shift)])
        if s.jit and s.solver == "rti":
            self.jit_status = "compiling"
            if self._split:
                self._jit_iter_job = jit_compile(self._qp_iter, wait=not s.jit_background)
                self._qp_iter_fn()
            else:
                self._jit_job = jit_compile(self._qp_shift, wait=not s.jit_background)
                self._poll_jit()

    def _make_conic(self, name, qp, ng_stage, robust: bool):
        """HPIPM with the stage structure for the 'rti'/'sqp' QPs: as the settings say, or in its
        robust mode (cold, 200 iterations, default tolerances) for the retry after a failure."""
        import casadi as ca

        s, H = self.settings, self.H
        if robust:
            hp = {"mode": "robust", "iter_max": 200, "warm_start": 0}
        else:
            hp = {"mode": s.hpipm_mode, "iter_max": s.hpipm_iter_max,
                  "warm_start": int(s.hpipm_warm_start and s.solver == "rti")}
            if s.hpipm_tol > 0 and s.solver == "rti":
                hp.update(res_g_max=s.hpipm_tol, res_b_max=s.hpipm_tol, res_d_max=s.hpipm_tol,
                          res_m_max=s.hpipm_tol)
            if s.hpipm_mu0 > 0:
                hp["mu0"] = s.hpipm_mu0
        opts = {"N": H, "nx": [NZ] * (H + 1), "nu": [NV] * H + [0], "ng": ng_stage,
                "print_time": False, "error_on_fail": False, "inf": 1e4, "hpipm": hp}
        return ca.conic(name, "hpipm", qp, opts)

    # -- JIT ---------------------------------------------------------------------------------
    def wait_jit(self, timeout: float | None = None) -> str:
        """Block until a background compile of the QP builder has finished (or ``timeout`` [s]) and
        swap the compiled builder in; returns :attr:`jit_status`."""
        for job in (self._jit_job, self._jit_iter_job):
            if job is not None:
                job.wait(timeout)
        self._poll_jit()
        if self._split:
            self._qp_iter_fn()
        return self.jit_status

    def _poll_jit(self) -> None:
        """Swap in the compiled QP builder once its compile is done (never blocks)."""
        job = self._jit_job
        if job is None or not job.done():
            return
        self._jit_job = None
        g, status = job.load_verified(self._qp_shift)
        if g is not None:
            self._qp_shift = g
            self._in_shift = None        # rebind the buffers to the compiled function
        self.jit_status = status

    # -- solve ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start and the last plan (``failures`` is kept)."""
        self._prev_w = None
        self._plan = None
        self._plan_offset = 0

    def _pack(self, ref_xy, boundary: Boundary, p) -> np.ndarray:
        return np.concatenate([ref_xy.reshape(-1), boundary.c.reshape(-1), boundary.n.reshape(-1),
                               boundary.lo, boundary.hi, p])

    def _check(self, x0, u_prev, ref_xy, boundary, p):
        H = self.H
        x0 = np.asarray(x0, float).reshape(-1) if np.size(x0) == NX else np.asarray(x0, float)
        if x0.shape != (NX,):
            raise LlampcInputError(f"x0 must have shape (6,), got {x0.shape}")
        u_prev = np.asarray(u_prev, float)
        if u_prev.shape != (NU,):
            raise LlampcInputError(f"u_prev must have shape (2,), got {u_prev.shape}")
        ref_xy = np.asarray(ref_xy, float)
        if ref_xy.shape != (H, 2):
            raise LlampcInputError(f"ref_xy must have shape ({H}, 2), got {ref_xy.shape}")
        if boundary is None:
            boundary = Boundary.free(H)
        elif not isinstance(boundary, Boundary):
            raise LlampcInputError(f"boundary must be a Boundary or None, got {type(boundary).__name__}")
        elif boundary.lo.shape != (H,):
            raise LlampcInputError(f"boundary must have H = {H} stages, got {boundary.lo.shape[0]}")
        if p is None:
            if self.model.p_nominal is None:
                raise LlampcInputError(f"model {self.model.name!r} has no p_nominal: pass p ({self.n_p},)")
            p = self.model.p_nominal
        p = np.asarray(p, float).reshape(-1)
        if p.shape != (self.n_p,):
            raise LlampcInputError(f"p must have shape ({self.n_p},), got {p.shape}")
        if self.settings.friction_scaled:
            p = friction_scaled(self.model.p_nominal, p)
        return x0, u_prev, ref_xy, boundary, p

    def solve(self, x0, u_prev, ref_xy, boundary: Boundary | None = None, p=None) -> MPCResult:
        """One MPC step from state ``x0`` (6,) with previously applied input ``u_prev`` (2,),
        reference positions ``ref_xy`` (H, 2) [m] for stages 1..H, ``boundary`` (or None) and model
        parameters ``p`` (n_p,) (None: the model's ``p_nominal``). Never raises on solver failure."""
        t0 = time.perf_counter()
        x0, u_prev, ref_xy, boundary, p = self._check(x0, u_prev, ref_xy, boundary, p)
        P = self._pack(ref_xy, boundary, p)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u_prev)) and np.all(np.isfinite(P))):
            return self._fail("non-finite input (x0, u_prev, ref, boundary or p)", x0, u_prev, t0)
        xu = np.concatenate([x0, u_prev])
        if self.settings.r_delta_friction > 0:
            self._steer_weight(p)
        step = {"rti": self._solve_rti, "sqp": self._solve_sqp, "ipopt": self._solve_ipopt}[self.settings.solver]
        try:
            w, ok, status, iters, cost = step(xu, P)
        except Exception as e:  # noqa: BLE001 - any solver exception is a failure, never raised
            return self._fail(f"exception: {type(e).__name__}: {e}", x0, u_prev, t0)
        if not ok:
            return self._fail(status, x0, u_prev, t0)
        w = np.asarray(w.full() if hasattr(w, "full") else w, float).reshape(-1)
        if not np.all(np.isfinite(w)):
            return self._fail("non-finite solution", x0, u_prev, t0)
        self._prev_w = w
        U, X, slack = self._unpack(w)
        self._plan, self._plan_offset = (U, X), 0
        return MPCResult(True, status, cost, U, X, iters, time.perf_counter() - t0, "none", slack=slack)

    def _steer_weight(self, p) -> None:
        """``[mpc] r_delta_friction``: the QP's Hessian with the steering-increment weight ``r_delta x f^e``
        for the friction ratio ``f`` of ``p`` (in place in the bound Hessian array, and the DM of the
        cold paths), only when the factor changes."""
        import casadi as ca

        nominal = self.model.p_nominal
        f = max(float((p[4] + p[5]) / (nominal[4] + nominal[5])), 1e-3)
        c = f ** self.settings.r_delta_friction
        if c == self._h_factor:
            return
        self._h_factor = c
        h = self._h0 + (c - 1.0) * self._h_steer
        self._H = ca.DM(self._H.sparsity(), h)
        if self._h_buf is not None:
            np.copyto(self._h_buf, h)

    def _cost(self, f, w, P) -> float:
        """``f(w, P)`` (the objective or the merit, CasADi functions built with ``r_delta``) plus what
        ``[mpc] r_delta_friction`` adds now, ``(factor - 1) r_delta sum ddelta_k^2``."""
        value = float(f.call([w, P])[0])
        return value + self._cost_extra(w) if self.settings.r_delta_friction > 0 else value

    def _cost_extra(self, w) -> float:
        """``(factor - 1) r_delta sum ddelta_k^2`` of ``w``: the objective's part the Hessian's
        ``r_delta_friction`` factor adds to the one built with ``r_delta``."""
        w = np.asarray(w.full() if hasattr(w, "full") else w, float).reshape(-1)
        return (self._h_factor - 1.0) * self.settings.r_delta * float(np.sum(w[self._steer_idx] ** 2))

    def _unpack(self, w) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Planned inputs ``(H, 2)``, predicted states ``(H+1, 6)`` and slacks ``(H,)`` of ``w``."""
        Zs = np.concatenate([np.asarray(w, float).reshape(-1), np.zeros(NV)]).reshape(self.H + 1, NZ + NV)
        return Zs[1:, NX:NZ].copy(), Zs[:, :NX].copy(), Zs[:-1, NZ + NU].copy()

    # -- 'rti' -----------------------------------------------------------------------------------
    def _solve_rti(self, xu, P):
        """One real-time iteration: warm-started on the buffers, or from a forward simulation when
        there is no previous solution (the first step, after a reset or a failure)."""
        if self._prev_w is None:
            return self._rti_from_simulation(xu, P)
        return self._rti_warm(xu, P)

    def _rti_from_simulation(self, xu, P):
        """One Gauss-Newton step at the forward simulation (CasADi's DM path; rare; never followed by
        the adaptive RTI's further steps)."""
        w, g, A, lba, uba, lbx, ubx = self._qp_init.call([xu, P])
        x_new, qp_cost, ok, qst = self._qp([self._H, g, A, lba, uba, lbx, ubx, w, *self._lam0])
        if not ok:
            return w, False, f"qp failed: hpipm status {qst}", 1, np.nan
        # one step only, whatever rti_max_iter: further steps from the forward simulation made the
        # next (warm) QP fail at a standing start (HPIPM: minimum step length), robust retry included
        x = np.asarray(x_new.full(), float).reshape(-1)
        w = np.asarray(w.full(), float).reshape(-1)
        return x, True, "rti", 1, self._rti_cost(x, qp_cost, w, P)

    def _rti_warm(self, xu, P):
        """One Gauss-Newton step at the shifted previous solution, on the bound numpy buffers."""
        if self._jit_job is not None:
            self._poll_jit()
        if self._in_shift is None:
            self._bind_rti_buffers()
        np.copyto(self._in_shift[0], self._prev_w)
        np.copyto(self._in_shift[1], xu)
        np.copyto(self._in_shift[2], P)
        if self._split:
            self._run_w_shift()         # the warm start into _out_shift[0], then the QP at it
            self._run_builder()
        else:
            self._run_shift()
        self._bind_qp()
        self._run_qp()
        st = self._fb_qp.stats()
        self.qp_iterations = int(st.get("iter_count", -1))
        w = self._out_shift[0]
        if st["success"]:
            x = self._out_qp[0].copy()
            if self.settings.rti_max_iter > 1:
                return self._rti_more(x, float(self._out_qp[1][0]), w.copy(), xu, P)
            return x, True, "rti", 1, self._rti_cost(x, float(self._out_qp[1][0]), w, P)
        # the fast solve failed: HPIPM's robust mode once, on the same data (DM path, rare)
        import casadi as ca

        w_, g, a, lba, uba, lbx, ubx = self._out_shift
        args = [self._H, ca.DM(g), ca.DM(self._A_sp, a), *(ca.DM(v) for v in (lba, uba, lbx, ubx)), ca.DM(w_),
                *self._lam0]
        x, qp_cost, ok, qst = self._robust_qp(args)
        if not ok:
            return w, False, f"qp failed: hpipm status {qst}", 1, np.nan
        x = np.asarray(x.full(), float).reshape(-1)
        return x, True, "rti", 1, self._rti_cost(x, qp_cost, w, P)

    def _rti_more(self, x, qp_cost: float, w, xu, P):
        """Further Gauss-Newton steps after the first (``[mpc] rti_max_iter``, ``rti_step``), each re-linearised
        at the last solution ``x`` (linearised at ``w``), its QP's interior point warm-started from
        ``x`` (HPIPM's warm start is primal only), while the last step moved more than
        ``rti_reiterate_tol``. A failed or non-finite step keeps ``x`` (counted in
        :attr:`NMPC.rti_extra_failures`). Returns what :meth:`_solve_rti` returns."""
        s = self.settings
        it = 1
        while it < s.rti_max_iter and self._rti_moved(x, w) > s.rti_reiterate_tol:
            x_new, new_cost, st = self._extra_qp(x, xu, P)
            self.qp_iterations += int(st.get("iter_count", 0))
            if not st["success"] or not np.all(np.isfinite(x_new)):
                self.rti_extra_failures += 1
                break
            it += 1
            if s.rti_step == "full":
                w, x, qp_cost = x, x_new, new_cost
            else:       # a shortened step: its cost is not the QP's, evaluated at the end
                w, x, qp_cost = x, self._shortened(x, x_new, P), np.nan
        cost = self._rti_cost(x, qp_cost, w, P) if np.isfinite(qp_cost) else self._objective(x, P)
        return x, True, "rti", it, cost

    def _extra_qp(self, x, xu, P):
        """``(solution, qp_cost, HPIPM's stats)`` of the QP linearised at ``x`` (a step after the
        first, only after a warm first step): on the bound numpy buffers (the builder's outputs are
        the first step's QP inputs)."""
        np.copyto(self._out_shift[0], x)          # the linearisation point, also the QP's x0
        np.copyto(self._in_shift[1], xu)
        np.copyto(self._in_shift[2], P)
        self._run_builder()
        self._bind_qp()
        self._run_qp()
        return self._out_qp[0].copy(), float(self._out_qp[1][0]), self._fb_qp.stats()

    def _run_builder(self) -> None:
        """The QP builder at any ``w`` on the bound buffers: the QP data at ``w = _out_shift[0]``
        (with ``xu, P = _in_shift[1:]``) into ``_out_shift[1:]``."""
        f = self._qp_iter_fn()
        if self._fb_iter is None:
            self._fb_iter, self._run_iter = f.buffer()
            for i, a in enumerate((self._out_shift[0], self._in_shift[1], self._in_shift[2])):
                self._fb_iter.set_arg(i, memoryview(a))
            for i, a in enumerate(self._out_shift[1:]):
                self._fb_iter.set_res(i, memoryview(a))
        self._run_iter()

    def _shortened(self, x, x_new, P):
        """The step ``x -> x_new`` halved (``rti_step = 'half'``) or line-searched (``'merit'``)."""
        if self.settings.rti_step == "half":
            return x + 0.5 * (x_new - x)
        return np.asarray(self._line_search(x, x_new - x, P), float).reshape(-1)

    def _rti_moved(self, x, w) -> float:
        """How far the step ``w -> x`` moved, as ``[mpc] rti_reiterate_on`` says (0 tolerance: inf)."""
        s = self.settings
        if s.rti_reiterate_tol <= 0:
            return np.inf
        if s.rti_reiterate_on == "u0":
            sl = slice(NZ + NV + NX, 2 * NZ + NV)         # u_0 = the inputs of z_1
            return float(np.max(np.abs(x[sl] - w[sl])))
        return float(np.max(np.abs(x - w)))

    def _objective(self, x, P) -> float:
        """The objective at ``x`` (``self._f_J``) on bound numpy buffers: the same evaluation as its
        ``call`` without the numpy <-> DM conversions (the adaptive RTI's shortened steps)."""
        if self._fb_J is None:
            self._fb_J, self._run_J = self._f_J.buffer()
            self._J_io = [np.zeros(self.nw), np.zeros(self._f_J.nnz_in(1)), np.zeros(1)]
            for i, a in enumerate(self._J_io):
                (self._fb_J.set_arg(i, memoryview(a)) if i < 2 else self._fb_J.set_res(0, memoryview(a)))
        np.copyto(self._J_io[0], x)
        np.copyto(self._J_io[1], P)
        self._run_J()
        if self.settings.r_delta_friction > 0:
            return float(self._J_io[2][0]) + self._cost_extra(x)
        return float(self._J_io[2][0])

    def _qp_iter_fn(self):
        """The QP builder at any ``w`` (compiled once its JIT compile is done, else interpreted)."""
        job = self._jit_iter_job
        if job is not None and job.done():
            self._jit_iter_job = None
            g, status = job.load_verified(self._qp_iter)
            if g is not None:
                self._qp_iter, self._fb_iter = g, None     # rebind the buffers to the compiled builder
            self.jit_status = status
        return self._qp_iter

    def _bind_rti_buffers(self) -> None:
        """Bind preallocated numpy arrays to the QP builder and the QP solver (``casadi.Function.buffer``):
        the warm RTI step then runs without numpy <-> ``casadi.DM`` conversions (what that saves:
        benchmarks/README.md). Every input and output has its own array (no aliasing between a
        function's inputs and outputs); the builder's outputs are the solver's inputs."""
        f, c = self._qp_shift, self._conic
        self._fb_iter = None                      # the extra steps' builder: bound again to the new arrays
        self._fb_shift, self._run_shift = f.buffer()
        self._in_shift = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]     # w_prev, xu, P
        self._out_shift = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]  # w, g, A, lba, uba, lbx, ubx
        for i, a in enumerate(self._in_shift):
            self._fb_shift.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out_shift):
            self._fb_shift.set_res(i, memoryview(a))
        self._fb_ws, self._run_w_shift = self._w_shift.buffer()   # the split first step's warm start
        for i, a in enumerate(self._in_shift):
            self._fb_ws.set_arg(i, memoryview(a))
        self._fb_ws.set_res(0, memoryview(self._out_shift[0]))
        w, g, A, lba, uba, lbx, ubx = self._out_shift
        self._h_buf = np.asarray(self._H.nonzeros(), float)
        given = {"h": self._h_buf, "g": g, "a": A, "lba": lba, "uba": uba,
                 "lbx": lbx, "ubx": ubx, "x0": w}
        self._in_qp = [memoryview(given.get(name, np.zeros(c.nnz_in(i)))) for i, name in enumerate(c.name_in())]
        self._out_qp = [np.zeros(c.nnz_out(i)) for i in range(c.n_out())]         # x, cost, lam_a, lam_x
        self._out_qp_mv = [memoryview(a) for a in self._out_qp]
        self._A_sp = self._conic.sparsity_in(2)
        self._next_qp = None                      # a buffer prepare() made for these arrays: not any more

    def _bind_qp(self) -> None:
        """A fresh buffer of the QP solver for every solve: a reused one keeps HPIPM's work memory
        from the previous solve, which its warm start then reads (other solutions than the
        ``call`` path, which gets fresh work vectors). The one :meth:`prepare` made, if any."""
        ready, self._next_qp = self._next_qp, None
        self._fb_qp, self._run_qp = ready if ready is not None else self._new_qp_buffer()

    def _new_qp_buffer(self) -> tuple:
        """A fresh buffer of the QP solver bound to the QP's numpy arrays: ``(buffer, run)``."""
        fb, run = self._conic.buffer()
        for i, a in enumerate(self._in_qp):
            fb.set_arg(i, a)
        for i, a in enumerate(self._out_qp_mv):
            fb.set_res(i, a)
        return fb, run

    def prepare(self) -> None:
        """Preparation phase (after the input is out, before the next :meth:`solve`): the fresh QP-solver
        buffer of the next warm RTI step made now, off the feedback path (its creation and binding: see
        benchmarks/README.md, "Step time"); a fresh buffer either way, so the same results."""
        if self._in_shift is not None and self._next_qp is None:
            self._next_qp = self._new_qp_buffer()

    def _rti_cost(self, x, qp_cost: float, w, P) -> float:
        """Objective at ``x`` from the QP's own objective ``x'(H0 + eps I)x / 2 + (g0 - eps w)'x``:
        ``J = qp_cost + eps (w'x - x'x / 2) + sum_k q_k |ref_k|^2``."""
        ref = P[0:2 * self.H]
        eps = self.settings.lm_reg
        return float(qp_cost + eps * (w @ x - 0.5 * (x @ x)) + self._qk @ (ref * ref))

    # -- QP solves ('rti' cold step, 'sqp') -----------------------------------------------------
    def _qp(self, args):
        """Solve one QP; ``(x, qp_cost, ok, status)``. HPIPM's robust mode is tried once on a failure."""
        out = self._conic.call(args)
        st = self._conic.stats()
        self.qp_iterations = int(st.get("iter_count", -1))
        if not st["success"]:
            return self._robust_qp(args)
        return out[0], float(out[1]), True, st.get("return_status")

    def _robust_qp(self, args):
        """The same QP in HPIPM's robust mode (after a failed fast solve); as :meth:`_qp`."""
        self.qp_retries += 1
        out = self._conic_robust.call(args)
        st = self._conic_robust.stats()
        self.qp_iterations = int(st.get("iter_count", -1))
        return out[0], float(out[1]), bool(st["success"]), st.get("return_status")

    # -- 'sqp' -----------------------------------------------------------------------------------
    def _solve_sqp(self, xu, P):
        """Gauss-Newton SQP with an L1-merit line search until the step is below ``sqp_tol``."""
        s = self.settings
        if self._prev_w is not None:
            w, g, A, lba, uba, lbx, ubx = self._qp_shift.call([self._prev_w, xu, P])
        else:
            w, g, A, lba, uba, lbx, ubx = self._qp_init.call([xu, P])
        status = "max_iter"
        for it in range(1, s.sqp_max_iter + 1):
            x_new, qp_cost, ok, qst = self._qp([self._H, g, A, lba, uba, lbx, ubx, w, *self._lam0])
            if not ok:
                return w, False, f"qp failed: hpipm status {qst}", it, np.nan
            dw = x_new - w
            if float(ca_norm_inf(dw)) <= s.sqp_tol:
                w = x_new
                status = "converged"
                break
            w = self._line_search(w, dw, P)
            g, A, lba, uba, lbx, ubx = self._qp_iter.call([w, xu, P])
        return w, True, status, it, self._cost(self._f_J, w, P)

    def _line_search(self, w, dw, P):
        """Backtracking on the L1 merit function: the full step if it decreases the merit, else
        halved up to 7 times (the last candidate is taken in any case)."""
        phi0 = self._cost(self._merit, w, P)
        alpha = 1.0
        for _ in range(8):
            cand = w + alpha * dw
            if self._cost(self._merit, cand, P) < phi0:
                break
            alpha *= 0.5
        return cand

    # -- 'ipopt' ---------------------------------------------------------------------------------
    def _solve_ipopt(self, xu, P):
        if self._prev_w is not None:
            w0 = self._f_shift.call([self._prev_w, xu, P])[0]
        else:
            w0 = self._f_init.call([xu, P])[0]
        lbx, ubx, lbg, ubg = self._bounds.call([xu, P])
        sol = self._nlp(x0=w0, p=P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        st = self._nlp.stats()
        return (sol["x"], bool(st["success"]), str(st["return_status"]),
                int(st.get("iter_count", -1)), float(sol["f"]))

    # -- fallback --------------------------------------------------------------------------------
    def _fail(self, status: str, x0, u_prev, t0) -> MPCResult:
        """Fallback: the last plan shifted by one more step, else a braking input."""
        self.failures += 1
        self._prev_w = None                      # re-initialise from a forward simulation
        H = self.H
        u_prev = np.asarray(u_prev, float)
        if self._plan is not None and self._plan_offset + 1 < H:
            self._plan_offset += 1
            U0, X0 = self._plan
            o = self._plan_offset
            U = np.concatenate([U0[o:], np.repeat(U0[-1:], o, axis=0)])
            X = np.concatenate([X0[o:], np.repeat(X0[-1:], o, axis=0)])
            if np.all(np.isfinite(u_prev)):
                U[0] = self.limits.clip(U[0], u_prev, self.settings.Ts)
            return MPCResult(False, status, float("nan"), U, X, 0, time.perf_counter() - t0, "shifted")
        self._plan = None
        steer = float(u_prev[1]) if np.isfinite(u_prev[1]) else 0.0
        steer = float(np.clip(steer, -self.limits.delta_max, self.limits.delta_max))
        vx = float(x0[3]) if np.isfinite(x0[3]) else 0.0
        d = self.limits.d_min if vx > 0.5 else max(0.0, self.limits.d_min)
        U = np.tile([d, steer], (H, 1))
        X = np.full((H + 1, NX), np.nan)
        return MPCResult(False, status, float("nan"), U, X, 0, time.perf_counter() - t0, "brake")
