"""Local least-squares refinement of the selected model: a Levenberg-Marquardt step per sample.

The model bank searches the whole prior, but with a wide prior its window argmin sits on a valley
of models whose wrong peak force ``D`` is compensated by wrong ``B, C`` (one window holds too little
of the tyre curve's bend). The samples of a few seconds of racing do pin all eight parameters down
(figures: benchmarks/README.md). :class:`WindowFit` keeps the last ``buffer`` samples and, every step,
takes one damped Gauss-Newton (Levenberg-Marquardt) step on ``log theta`` for the weighted squared
one-step errors over them, each sample weighted by ``exp(-age / memory)`` (so a friction change is
followed). The search starts from, and jumps to, the bank's selected model whenever that one predicts
the buffer ``1 / jump`` times better (the bank is the global search, the fit the local one). When the
estimate has been trusted once and the newest ``recent`` samples fit ``change`` times worse than the
older ones (a sudden friction change), the buffer restarts with them and only ``Df, Dr`` are fitted
for ``memory`` steps, with the shorter time constant ``hold_memory x memory``: the shape learned before
is kept (two time scales) instead of bending to data of two frictions, and the peak forces follow at
once. The estimate's spread is
the Gauss-Newton standard deviation of ``mu``, ``sqrt(g' (J'J)^-1 g s^2)``.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import LlampcInputError
from ..vehicle import MODELS, friction_coefficient, rk4
from .lookback import MU_CORRECTIONS
from .refine import Posterior

_FD = 1e-4
"""Finite-difference step in ``log theta`` of the Jacobian."""
_PEAK = np.array([0, 0, 0, 0, 1, 1, 0, 0], float)
"""The columns of ``Df, Dr`` in ``theta``."""


class WindowFit:
    """One Levenberg-Marquardt step per sample over a buffer of samples (see the module docstring).

    Parameters
    ----------
    settings : :class:`~llampc.adaptation.refine.RefineSettings` (``buffer``, ``memory``, ``damping``).
    box : ``(lo (8,), hi (8,))``: the prior in absolute units (the fit stays inside).
    consts : the bank's ``[lf, lr, m, Iz, Cm1, Cm2]``; weights : the 6 error weights; dt : period [s].
    """

    def __init__(self, settings, box, consts, weights, dt: float, substeps: int = 1):
        self.settings = settings
        self.lo, self.hi = (np.log(np.asarray(b, np.float64)) for b in box)
        self.consts = np.asarray(consts, np.float64)
        self.sw = np.sqrt(np.asarray(weights, np.float64))
        self.dt, self.substeps = float(dt), int(substeps)
        m = int(settings.buffer)
        self._x = np.zeros((m, 6))
        self._u = np.zeros((m, 2))
        self._d = np.zeros((m, 6))
        self._f = MODELS["dynamic"].numpy  # batch-first: (1, n) samples x (k, 1) parameter sets
        self._g = np.zeros(8)
        self.reset()

    @property
    def ready(self) -> bool:
        """Whether the controller uses the estimate: ``warmup`` samples seen since the start and its
        ``mu_std`` below ``trust`` (else the bank's estimate and model; before the first trusted sample
        the model of ``start_model``)."""
        p = self.posterior
        return (self._seen >= self.settings.warmup and p is not None
                and bool(p.mu_std < self.settings.trust))

    def reset(self) -> None:
        """Forget the samples and the estimate."""
        self._seen = 0
        self._n = 0
        self._pos = 0
        self.log_theta: np.ndarray | None = None
        self._lam = float(self.settings.damping)
        self._hold = 0
        self._since = 0  # samples since the last LM step
        self._was_trusted = False  # no change detection before: no shape learned yet to hold
        self.changes = 0
        """Friction changes detected (each restarts the buffer and fits Df, Dr alone for a while)."""
        self.last_peak_scale: float | None = None
        """The factor :meth:`peak_scale` found last (None before)."""
        self.last_residual: np.ndarray | None = None
        """The estimate's one-step residual ``x_obs - f(x_prev, u_prev)`` (6,) on the newest sample, as
        :meth:`peak_scale` (with a factor 1 among its factors) found it last; NaN where an error weight is 0."""
        self.last_sample: tuple | None = None
        """That sample ``(x_prev, u_prev, x_obs)`` (the heading's increment wrapped)."""
        self.posterior: Posterior | None = None

    def add(self, x_prev, u_prev, x_obs) -> None:
        """Store a sample (finite, float64 (6,), (2,), (6,))."""
        i = self._pos
        self._seen += 1
        self._x[i], self._u[i] = x_prev, u_prev
        d = np.asarray(x_obs, np.float64) - x_prev
        d[2] = math.remainder(d[2], 2 * math.pi)
        self._d[i] = d
        self._pos = (i + 1) % self._x.shape[0]
        self._n = min(self._n + 1, self._x.shape[0])

    def _residuals(self, log_thetas: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """Weighted residuals ``(k, n, 6)`` of the parameter sets ``exp(log_thetas) (k, 8)`` on the buffer
        (``idx``: on those rows of it only, without the forgetting weights)."""
        if idx is not None:
            return (self._one_step(log_thetas, self._x[idx][None], self._u[idx][None]) - self._d[idx][None]) * self.sw
        n = self._n
        r = self._one_step(log_thetas, self._x[:n][None], self._u[:n][None]) - self._d[:n][None]
        age = (self._pos - 1 - np.arange(n)) % self._x.shape[0]
        tau = self.settings.memory * (self.settings.hold_memory if self._hold > 0 else 1.0)
        return r * (self.sw * np.exp(-0.5 * age / tau)[:, None])

    def _one_step(self, log_thetas: np.ndarray, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One-step increments ``(k, n, 6)`` of the parameter sets from ``x0 (1, n, 6)``."""
        return rk4(self._f, x0, u, np.exp(log_thetas)[:, None, :], self.consts, self.dt, self.substeps) - x0

    def peak_scale(self, m: int, factors: np.ndarray) -> float | None:
        """The factor of ``factors`` on the estimate's ``Df, Dr`` whose model predicts the last ``m``
        samples best (the shape held: a drop test under noise, :class:`~llampc.adaptation.friction.PeakDropTest`);
        None before an estimate or ``m`` samples. With a factor 1 among ``factors`` it also notes the
        estimate's residual on the newest sample (:attr:`last_residual`, :attr:`last_sample`)."""
        if self.log_theta is None or self._n < m:
            return None
        idx = (self._pos - 1 - np.arange(int(m))) % self._x.shape[0]
        th = np.repeat(self.log_theta[None], len(factors), axis=0)
        th[:, 4:6] += np.log(np.asarray(factors, np.float64))[:, None]
        r = self._residuals(th, idx)
        self.last_peak_scale = float(factors[int(np.argmin(np.einsum("kni,kni->k", r, r)))])
        one = np.flatnonzero(np.asarray(factors, np.float64) == 1.0)
        if one.size:  # the estimate's own residual on the newest sample (weighted by sw > 0 only)
            i = int(idx[0])
            self.last_residual = np.divide(-r[int(one[0]), 0], self.sw, out=np.full(6, np.nan), where=self.sw > 0)
            self.last_sample = (self._x[i], self._u[i], self._x[i] + self._d[i])
        return self.last_peak_scale

    def rescale_peaks(self, c: float) -> None:
        """A friction drop caught outside the fit (a drop test's factor ``c`` on ``Df, Dr``, ``0 < c < 1``):
        the estimate's ``Df, Dr`` times ``c`` at once, then ``Df, Dr`` alone fitted for ``memory`` steps
        with the short time constant, as after the fit's own change test but on the whole buffer (``[refine]
        peak_refit``: a restart on a few noisy samples lets the full fit wander off afterwards)."""
        if self.log_theta is None or not 0.0 < c < 1.0:
            return
        self.log_theta = np.clip(self.log_theta + math.log(c) * _PEAK, self.lo, self.hi)
        self._hold = int(self.settings.memory)
        p, theta = self.posterior, np.exp(self.log_theta)
        if p is not None:
            mu = float(friction_coefficient(theta[4], theta[5], self.consts[2]))
            self.posterior = Posterior(mu, p.mu_std, theta)

    def observe(self, look, x_prev, u_prev, x_obs) -> Posterior | None:
        """Add the sample the look-back ``look`` has just taken and step from its selection."""
        self.add(x_prev, u_prev, x_obs)
        best = look.best if look.ready else None
        return self.step(None if best is None else look.bank.theta[best])

    def step(self, bank_theta: np.ndarray | None) -> Posterior | None:
        """One LM step from the current estimate (or from ``bank_theta`` (8,), the bank's selection, when
        that predicts the buffer better); returns the estimate (None before the first ``bank_theta``).
        While the estimate is trusted, only every ``lm_every``-th sample takes the step; the others
        only check for a friction change and for the bank's selection (no Jacobian)."""
        cand = None
        if bank_theta is not None:
            cand = np.clip(np.log(np.asarray(bank_theta, np.float64)), self.lo, self.hi)
            if self.log_theta is None:
                self.log_theta, cand = cand, None
        if self.log_theta is None or self._n < 8:
            return self.posterior
        if self._hold > 0:
            cand = None  # its buffer holds the few samples the window argmin was chosen on: no restart
        th = self.log_theta
        light = self.settings.lm_every > 1 and self._hold == 0 and self.ready and self._since + 1 < self.settings.lm_every
        pts = np.vstack(([th] if light else [th, th + _FD * np.eye(8)]) + ([cand] if cand is not None else []))
        r3 = self._residuals(pts)
        if cand is not None and np.sum(r3[-1] ** 2) < self.settings.jump * np.sum(r3[0] ** 2):
            self.log_theta = cand  # the bank's selection predicts the buffer much better: restart there
            return self.step(None)
        if self._was_trusted and self._changed(r3[0]):
            return self.step(None)
        if light:
            self._since += 1
            return self.posterior
        self._since = 0
        return self._lm(th, r3[:9].reshape(9, -1))

    def _lm(self, th: np.ndarray, r: np.ndarray) -> Posterior:
        """The damped Gauss-Newton step from ``th`` with the residuals ``r (9, n 6)`` at ``th`` and its 8
        finite-difference neighbours."""
        J = (r[1:] - r[0]).T / _FD
        if self._hold > 0:  # after a detected change: the shape is kept, Df and Dr move
            self._hold -= 1
            J = J * _PEAK
        JtJ, g = J.T @ J, J.T @ r[0]
        cost = float(r[0] @ r[0])
        A = JtJ + self._lam * np.diag(np.diag(JtJ) + 1e-12)
        try:
            step = -np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            step = np.zeros(8)
        new = np.clip(th + step, self.lo, self.hi)
        rn = self._residuals(new[None]).ravel()
        if float(rn @ rn) < cost:
            self.log_theta, self._lam = new, max(self._lam / 3.0, 1e-9)
        else:
            self._lam = min(self._lam * 3.0, self.settings.damping_max)
        self.posterior = self._estimate(JtJ, cost, r.shape[1])
        self._was_trusted = self._was_trusted or self.ready
        return self.posterior

    def _changed(self, r0: np.ndarray) -> bool:
        """Whether the newest ``recent`` samples fit the estimate ``change`` times worse than the older
        ones (a sudden friction change): then only those are kept and the shape is held."""
        s = self.settings
        n, k = self._n, int(s.recent)
        if n < 2 * k:  # also while a hold runs: a drop that goes on after its detection restarts again
            return False
        m = self._x.shape[0]
        age = (self._pos - 1 - np.arange(n)) % m
        tau = s.memory * (s.hold_memory if self._hold > 0 else 1.0)
        e = np.sum(r0 ** 2, axis=1) * np.exp(age / tau)  # the errors without the forgetting weights
        new, old = e[age < k].mean(), e[age >= k].mean()
        if not new > s.change * old:
            return False
        self._restart(k)
        self.changes += 1
        return True

    def _restart(self, k: int) -> None:
        """Keep only the newest ``k`` samples and fit ``Df, Dr`` alone for ``memory`` steps."""
        m = self._x.shape[0]
        keep = (self._pos - k + np.arange(k)) % m
        for a in (self._x, self._u, self._d):
            a[:k] = a[keep].copy()
        self._n, self._pos = k, k % m
        self._hold = int(self.settings.memory)

    def _estimate(self, JtJ: np.ndarray, cost: float, nres: int) -> Posterior:
        theta = np.exp(self.log_theta)
        mu = float(friction_coefficient(theta[4], theta[5], self.consts[2]))
        per_n = mu / (theta[4] + theta[5])  # d mu / d D
        self._g[4], self._g[5] = theta[4] * per_n, theta[5] * per_n
        s2 = cost / max(nres - 8, 1)
        try:
            var = float(self._g @ np.linalg.solve(JtJ + 1e-12 * np.eye(8), self._g)) * s2
        except np.linalg.LinAlgError:
            var = float("nan")
        return Posterior(float(mu), math.sqrt(max(var, 0.0)), theta)


_PEAK_COLS = [4, 5]
_STIFF_COLS = [0, 1]


class PeakCorrection:
    """A stateless local correction of the look-back's model: a few Gauss-Newton steps on a common
    log-factor ``a`` of ``Df, Dr`` (``"peak"``; ``"peak-stiffness"``: also a common log-factor ``b`` of
    ``Bf, Br``) over the last ``samples`` samples, each step from the model it is given.

    Why: at constant grip the same best models stay best all race, so the sampling error of their mean
    ``Df, Dr`` is a per-seed bias of the friction estimate that no smoothing removes (benchmarks/README.md,
    "A local peak correction of the look-back's model"). Only the samples are kept between steps, so
    after a friction change the correction follows as fast as its samples do. In the samples below the
    tyres' peak only ``B C D`` is identified, hence the variant with ``B``: a Levenberg-Marquardt
    damping ``damping x diag`` leaves a direction the samples do not pin down at the bank's value.

    Parameters
    ----------
    mode : ``"peak"`` or ``"peak-stiffness"``; samples : the buffer (>= 2); consts, weights, dt, substeps :
        the bank's constants, error weights, period and RK4 sub-steps; iters : Gauss-Newton steps;
        max_step : the largest change of a log-factor per step; damping : the LM factor; jit : compile the
        normal equations' CasADi function to C on the JIT worker thread (:mod:`llampc.jit`) and swap it in
        when done (bitwise the interpreted function's outputs: :attr:`jit_status`).
    """

    def __init__(self, mode: str, samples: int, consts, weights, dt: float, substeps: int = 1, iters: int = 1,
                 max_step: float = 0.1, damping: float = 1e-3, jit: bool = False):
        if mode not in MU_CORRECTIONS[1:]:
            raise LlampcInputError(f"PeakCorrection mode must be one of {MU_CORRECTIONS[1:]}, got {mode!r}")
        if int(samples) < 2 or int(iters) < 1:
            raise LlampcInputError(f"PeakCorrection needs samples >= 2 and iters >= 1, got {samples}, {iters}")
        self.mode, self.iters = mode, int(iters)
        self.max_step, self.damping = float(max_step), float(damping)
        self.consts = np.asarray(consts, np.float64)
        self.sw = np.sqrt(np.asarray(weights, np.float64))
        self.dt, self.substeps = float(dt), int(substeps)
        self._p = 1 if mode == "peak" else 2
        self._x = np.zeros((int(samples), 6))
        self._u = np.zeros((int(samples), 2))
        self._d = np.zeros((int(samples), 6))
        self._theta, self._v, self._mask = np.zeros(8), np.zeros(self._p), np.zeros(int(samples))
        self._out = [np.zeros(1), np.zeros(self._p), np.zeros(self._p * self._p)]
        self._f = self._normal_equations(int(samples))
        self._bind(self._f)
        self._jit = None
        self.jit_status = "off"
        """``"off"`` (interpreted), ``"compiling"``, ``"compiled"`` / ``"cached"`` (the compiled function
        runs), or why it does not (:func:`llampc.jit.jit_compile`'s statuses)."""
        if jit:
            from ..jit import jit_compile

            self._jit, self.jit_status = jit_compile(self._f, wait=False), "compiling"
            self._poll_jit()
        self.reset()

    def _bind(self, f) -> None:
        """Bind the buffers to ``f`` once: CasADi reads the (m, 6) C-order buffers as its column-major
        (6, m) inputs."""
        self._fb, self._run = f.buffer()
        for i, a in enumerate((self._theta, self._v, self._x, self._u, self._d, self._mask)):
            self._fb.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._fb.set_res(i, memoryview(a))

    def _poll_jit(self) -> None:
        """Swap in the compiled function once its compile is done and it gives the interpreted one's
        outputs bitwise (:func:`llampc.jit.verified`; never blocks)."""
        job = self._jit
        if job is None or not job.done():
            return
        self._jit = None
        g, status = job.load_verified(self._f)
        if g is not None:
            self._bind(g)
        self.jit_status = status

    def wait_jit(self, timeout: float | None = None) -> str:
        """Block until a background compile has finished (or ``timeout`` [s]) and swap it in; returns
        :attr:`jit_status`."""
        if self._jit is not None:
            self._jit.wait(timeout)
            self._poll_jit()
        return self.jit_status

    def _normal_equations(self, m: int):
        """A CasADi function ``(theta (8,), v (p,), X (6, m), U (2, m), D (6, m), mask (1, m)) -> (cost,
        J' r (p,), J' J (p, p))`` of the weighted one-step residuals ``r`` of ``theta`` at the log-factors
        ``v`` (``J = dr/dv`` by algorithmic differentiation; ``mask`` 0 leaves out a buffer column not yet
        filled). One call per Gauss-Newton step instead of a numpy RK4 over the buffer per evaluation:
        the correction runs in the controller's feedback phase (see benchmarks/README.md)."""
        import casadi as ca

        p = self._p
        th, v = ca.SX.sym("theta", 8), ca.SX.sym("v", p)
        X, U, D, mask = ca.SX.sym("X", 6, m), ca.SX.sym("U", 2, m), ca.SX.sym("D", 6, m), ca.SX.sym("mask", 1, m)
        peak = ca.exp(v[0])
        stiff = ca.exp(v[1]) if p == 2 else 1.0
        tv = ca.vertcat(th[0] * stiff, th[1] * stiff, th[2], th[3], th[4] * peak, th[5] * peak, th[6], th[7])
        f = MODELS["dynamic"].casadi_function(self.consts, "peak_rhs")
        h = self.dt / self.substeps
        x = X
        fm = f.map(m)
        for _ in range(self.substeps):
            k1 = fm(x, U, tv)
            k2 = fm(x + 0.5 * h * k1, U, tv)
            k3 = fm(x + 0.5 * h * k2, U, tv)
            k4 = fm(x + h * k3, U, tv)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        r = ca.vec(((x - X - D) * ca.DM(self.sw)) * ca.repmat(mask, 6, 1))
        J = ca.jacobian(r, v)
        return ca.Function("peak_gn", [th, v, X, U, D, mask], [ca.dot(r, r), J.T @ r, J.T @ J])

    def reset(self) -> None:
        """Forget the samples."""
        self._n = 0
        self._pos = 0
        self._mask[:] = 0.0
        self._x[:] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0)  # empty columns: finite dynamics, masked out
        self._u[:] = 0.0
        self._d[:] = 0.0
        self.factors = np.zeros(self._p)
        """The log-factors ``a`` (and ``b``) of the last :meth:`correct` (zeros before one)."""

    def add(self, x_prev, u_prev, x_obs) -> None:
        """Store an accepted sample (finite, (6,), (2,), (6,))."""
        i = self._pos
        self._x[i], self._u[i] = x_prev, u_prev
        d = np.asarray(x_obs, np.float64) - x_prev
        d[2] = math.remainder(d[2], 2 * math.pi)
        self._d[i] = d
        self._mask[i] = 1.0
        self._pos = (i + 1) % self._x.shape[0]
        self._n = min(self._n + 1, self._x.shape[0])

    def _step(self) -> tuple | None:
        """The damped Gauss-Newton step ``-(A + damping diag(A) + 1e-12 I)^-1 g`` from the last call's
        outputs, each component clipped to ``max_step``; None when not finite. The damped matrix is made
        entry by entry with the array expression's IEEE operations (``+ 0.0`` off the diagonal, which
        turns a -0.0 into 0.0 as adding the zero entries does), so the step is bitwise the same; the
        scalars save the array calls' overhead in the feedback phase."""
        g, a, p, d = self._out[1], self._out[2], self._p, self.damping
        rows = [[float(a[i * p + j]) + 0.0 for j in range(p)] for i in range(p)]
        for i in range(p):
            aii = float(a[i * p + i])
            rows[i][i] = (aii + d * aii) + 1e-12
        step = -np.linalg.solve(np.array(rows), g)
        out = []
        for s_ in step.tolist():
            if not math.isfinite(s_):
                return None
            out.append(min(max(s_, -self.max_step), self.max_step))
        return tuple(out)

    def correct(self, theta) -> np.ndarray:
        """``theta (8,)`` corrected on the stored samples (itself with fewer than 2); the log-factors in
        :attr:`factors`. Each Gauss-Newton step after the first is taken only if the one before lowered
        the squared error (the last one is not checked: one evaluation less; see benchmarks/README.md)."""
        theta = np.asarray(theta, np.float64)
        v = [0.0] * self._p
        self.factors = np.zeros(self._p)
        if self._n < 2:
            return theta.copy()
        if self._jit is not None:
            self._poll_jit()
        np.copyto(self._theta, theta)
        last_cost, last_v = math.inf, v
        for _ in range(self.iters):
            self._v[:] = v
            self._run()
            cost = float(self._out[0][0])
            if not cost < last_cost:  # the last step raised the error: back to where it started
                v = last_v
                break
            last_cost, last_v = cost, v
            step = self._step()
            if step is None:  # (a non-finite sample cannot get here; keep the model as it is)
                break
            v = [vi + si for vi, si in zip(v, step, strict=True)]
        self.factors = np.array(v)
        e = np.exp(self.factors)
        theta = theta.copy()
        theta[_PEAK_COLS] *= e[0]
        if self._p == 2:
            theta[_STIFF_COLS] *= e[1]
        return theta

    @classmethod
    def from_lookback(cls, lookback) -> "PeakCorrection | None":
        """The correction of ``lookback.settings`` (``mu_correct``, ``mu_correct_samples`` (0: the window),
        ``mu_correct_iters``, ``mu_correct_jit``) over its bank, or None when ``mu_correct`` is ``"off"`` or the bank holds
        another structure than ``"dynamic"`` (the correction's model; remark 2's mixed banks go uncorrected)."""
        s = getattr(lookback, "settings", None)
        mode = getattr(s, "mu_correct", "off")
        if mode == "off" or tuple(lookback.bank.structures) != ("dynamic",):
            return None
        m = int(s.mu_correct_samples) or int(lookback.window)
        return cls(mode, max(m, 2), lookback.bank.consts, lookback.weights, s.dt, s.substeps, s.mu_correct_iters,
                   jit=bool(getattr(s, "mu_correct_jit", False)))
