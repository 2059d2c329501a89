"""Prediction models of the NMPC: a CasADi right-hand side with its own parameter vector.

A :class:`PredictionModel` is what :class:`llampc.control.NMPC` predicts with. The model's
parameters ``p`` (shape ``(n_p,)``) are *parameters* of the one optimisation problem the NMPC
builds, so any parameter vector (the nominal car, any bank model ``theta``, the output weights of
a learned tire model) is used without rebuilding anything.

Layouts (see :mod:`llampc.vehicle.dynamics`): state ``x = [x, y, psi, vx, vy, omega]`` (6,),
input ``u = [d, delta]`` (2,). Discretisation: ``substeps`` classical RK4 steps over ``Ts`` with
the input held, i.e. exactly :func:`llampc.vehicle.rk4`, evaluated on CasADi symbols.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..errors import LlampcInputError
from ..settings import check_value, integer
from ..vehicle import NTHETA, NU, NX, ORCA, get_model, rk4


@dataclass(frozen=True)
class PredictionModel:
    """A continuous-time model ``xdot = rhs(x[6], u[2], p[n_p])`` the NMPC predicts with.

    Build it with :meth:`from_structure` (the vehicle models, ``p = theta``) or :meth:`from_casadi`
    (any CasADi expression with any parameter vector).
    """

    name: str
    """Short name, used in CasADi function names and diagnostics."""
    n_p: int
    """Number of model parameters (length of ``p``)."""
    rhs: Callable[[Any, Any, Any], Any]
    """``rhs(x, u, p) -> xdot`` on CasADi column vectors (SX or MX) of sizes 6, 2, ``n_p``."""
    substeps: int = 1
    """RK4 sub-steps per sampling period ``Ts`` (``>= 1``)."""
    p_nominal: np.ndarray | None = None
    """Optional default parameter vector ``(n_p,)`` (e.g. the nominal ORCA ``theta``)."""
    consts: np.ndarray | None = None
    """The fixed constants ``[lf, lr, m, Iz, Cm1, Cm2]`` of a vehicle-structure model (None for
    :meth:`from_casadi` models); the NMPC's yaw-rate bound needs the mass."""

    def __post_init__(self):
        check_value("PredictionModel.n_p", self.n_p, integer(0))
        check_value("PredictionModel.substeps", self.substeps, integer(1))
        if self.p_nominal is not None:
            p = np.asarray(self.p_nominal, float).reshape(-1)
            if p.shape != (self.n_p,) or not np.all(np.isfinite(p)):
                raise LlampcInputError(f"PredictionModel.p_nominal must be {self.n_p} finite numbers, "
                                       f"got shape {np.shape(self.p_nominal)}")
            object.__setattr__(self, "p_nominal", p)
        import casadi as ca

        x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", self.n_p)
        try:
            out = self.rhs(x, u, p)
        except Exception as e:  # noqa: BLE001 - report what the user's rhs did wrong
            raise LlampcInputError(f"PredictionModel {self.name!r}: rhs(x[6], u[2], p[{self.n_p}]) "
                                   f"failed on CasADi symbols: {e}") from None
        if isinstance(out, (list, tuple)):
            out = out[0]
        if not hasattr(out, "shape") or tuple(out.shape) != (NX, 1):
            raise LlampcInputError(f"PredictionModel {self.name!r}: rhs must return a (6, 1) vector, "
                                   f"got shape {getattr(out, 'shape', None)}")

    # -- factories ---------------------------------------------------------------------------
    @classmethod
    def from_structure(cls, structure: str = "dynamic", consts=None, substeps: int = 1) -> "PredictionModel":
        """A vehicle model structure (``"dynamic"`` | ``"kinematic"``) with ``p = theta`` (``n_p = 8``).

        ``consts`` are the fixed constants ``[lf, lr, m, Iz, Cm1, Cm2]`` (default ``ORCA.fixed``),
        embedded as numbers; ``p_nominal`` is ``ORCA.theta``.
        """
        import casadi as ca

        try:
            ms = get_model(structure)
        except KeyError as e:
            raise LlampcInputError(str(e).strip('"')) from None
        c = np.asarray(ORCA.fixed if consts is None else consts, float).reshape(-1)
        if c.shape != (6,) or not np.all(np.isfinite(c)):
            raise LlampcInputError(f"consts must be 6 finite numbers [lf, lr, m, Iz, Cm1, Cm2], got shape {c.shape}")
        cdm = ca.DM(c)
        return cls(name=structure, n_p=NTHETA, rhs=lambda x, u, p: ms.casadi(x, u, p, cdm),
                   substeps=substeps, p_nominal=ORCA.theta.copy(), consts=c.copy())

    @classmethod
    def from_casadi(cls, name: str, rhs, n_p: int, substeps: int = 1, p_nominal=None) -> "PredictionModel":
        """Any model: ``rhs`` is a ``casadi.Function`` ``(x[6], u[2], p[n_p]) -> xdot[6]`` or a
        Python callable building that expression from CasADi symbols (e.g. an ELM tire model whose
        output weights are ``p``, ``n_p ~ 100``)."""
        return cls(name=name, n_p=int(n_p), rhs=rhs, substeps=substeps, p_nominal=p_nominal)

    # -- discretisation ----------------------------------------------------------------------
    def discrete(self, x, u, p, Ts: float):
        """Symbolic one-period prediction ``x+ = rk4(rhs, x, u, p, Ts, substeps)`` (CasADi)."""
        f = lambda xx, uu, pp, _c: _first(self.rhs(xx, uu, pp))  # noqa: E731
        return rk4(f, x, u, p, None, Ts, self.substeps)

    def discrete_function(self, Ts: float):
        """``casadi.Function`` ``F(x[6], u[2], p[n_p]) -> x+[6]`` over one period ``Ts`` [s]."""
        import casadi as ca

        x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", self.n_p)
        return ca.Function(f"F_{self.name}", [x, u, p], [self.discrete(x, u, p, Ts)],
                           ["x", "u", "p"], ["x_next"])

    def simulate(self, x0, U, p, Ts: float) -> np.ndarray:
        """Numeric rollout: states ``(H+1, 6)`` from ``x0`` (6,) under inputs ``U`` (H, 2)."""
        F = self.discrete_function(Ts)
        U = np.asarray(U, float)
        X = [np.asarray(x0, float).reshape(NX)]
        for k in range(U.shape[0]):
            X.append(np.asarray(F(X[-1], U[k], np.asarray(p, float))).reshape(NX))
        return np.array(X)


def _first(out):
    return out[0] if isinstance(out, (list, tuple)) else out
