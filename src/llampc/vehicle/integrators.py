"""Fixed-step integrators, separate from the dynamics (they work on numpy arrays and CasADi).

``step = rk4(f, x, u, theta, consts, dt, substeps)`` integrates ``xdot = f(x, u, theta, consts)``
over ``dt`` with ``u`` held constant (zero-order hold), in ``substeps`` classical RK4 steps.
``f`` is any callable with that signature, e.g. :meth:`ModelStructure.numpy` or
:meth:`ModelStructure.casadi`, so the bank, the plant and the MPC share one integrator.
"""

from __future__ import annotations


def rk4(f, x, u, theta, consts, dt: float, substeps: int = 1):
    """Classical 4th-order Runge-Kutta over ``dt`` in ``substeps`` equal steps (ZOH input)."""
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, u, theta, consts)
        k2 = f(x + 0.5 * h * k1, u, theta, consts)
        k3 = f(x + 0.5 * h * k2, u, theta, consts)
        k4 = f(x + h * k3, u, theta, consts)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x

