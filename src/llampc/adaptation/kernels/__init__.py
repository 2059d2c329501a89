"""Bank kernels: the weighted squared one-step prediction error of every model of a bank.

Interface (:class:`BankKernel`)::

    kernel = make_kernel(bank, weights, backend="auto", substeps=1, threads=2)
    e = kernel.step(x_prev (6,), u_prev (2,), x_obs (6,), dt, out=None)   # -> (N,)

``e[j] = sum_i w_i (f_j(x_prev, u_prev)_i - x_obs_i)^2`` where ``f_j`` is one RK4 step over ``dt``
(in ``substeps`` sub-steps, :func:`llampc.vehicle.rk4`) of model ``j``'s structure with its
parameters. A new backend (GPU: JAX, torch) only has to implement :class:`BankKernel` for one
structure group and register in :data:`BACKENDS`; the look-back and the controller do not change.

Precision: ``x`` and ``y`` do not enter the dynamics, so every backend predicts from ``x_prev``
with its position moved to the origin and compares the predicted *increment* with
``x_obs - x_prev`` computed in float64 before any cast: float32 backends keep sub-micrometre
resolution anywhere on the track. ``psi`` only enters through sin/cos and is wrapped to
``[-pi, pi]`` for the float32 backends; the heading increment is wrapped to ``[-pi, pi]`` too, so
an observer that wraps ``psi`` between two steps does not add ``(2 pi)^2`` to every error.

Backends (:func:`available_backends`):

* ``"numpy64"`` (alias ``"numpy"``): float64 reference, every structure, exactly
  :func:`llampc.vehicle.rk4` on :data:`llampc.vehicle.MODELS`.
* ``"numpy32"``: the same equations in float32 numpy (fallback when the C module is missing).
* ``"c"``: compiled float32 kernel (``_bank_c``, OpenMP threads, SIMD clones) for the
  ``"dynamic"`` structure; the models of any other structure in a mixed bank go through the
  ``numpy32`` path and their errors are scattered into the same output.
* ``"auto"``: ``"c"`` when the compiled module imports, else ``"numpy32"``; the chosen kernel's
  :attr:`BankKernel.name` says which.
"""

from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod

import numpy as np

from ...errors import LlampcInputError
from ...settings import check_value, integer
from ...vehicle import MODELS, rk4
from ...vehicle.dynamics import NUMPY_OPS
from .interface import weights_array

OMP_WAIT_POLICY_DEFAULT = "PASSIVE"
"""``OMP_WAIT_POLICY`` set for the process before the kernel (and with it libgomp) loads, unless the
environment already sets it: spinning idle threads slow the kernel down badly on a loaded machine and
gain little on a quiet one (see benchmarks/README.md). It applies to every OpenMP library of the
process that loads libgomp after this module (none of llampc's other dependencies does); set
``OMP_WAIT_POLICY=active`` to keep spinning."""
os.environ.setdefault("OMP_WAIT_POLICY", OMP_WAIT_POLICY_DEFAULT)

try:  # the optional compiled module (built by setup.py; absent without a C compiler)
    from . import _bank_c  # type: ignore[attr-defined]
    C_IMPORT_ERROR: str | None = None
except ImportError as exc:  # pragma: no cover - depends on the build
    _bank_c = None
    C_IMPORT_ERROR = str(exc)

COMPARE_PARALLEL_MIN_MODELS = 200_000
"""Bank size from which :meth:`CKernel.window_from_prediction` (the look-back's comparison with a prepared
prediction) runs on the kernel's threads; below, on one: waking a second thread for this memory pass
costs more than it saves on smaller banks (see benchmarks/README.md)."""

BACKENDS = ("auto", "numpy64", "numpy", "numpy32", "c")
"""Backend names :func:`make_kernel` accepts."""

TWO_PI = 2.0 * math.pi


def c_available() -> bool:
    """Whether the compiled kernel module imported."""
    return _bank_c is not None


def c_build_info() -> dict:
    """How the compiled module was built (``{}`` when it is not available)."""
    return dict(_bank_c.build_info()) if _bank_c is not None else {}


def available_backends() -> list[str]:
    """Backends usable on this machine (``"c"`` only when the compiled module imports)."""
    return ["numpy64", "numpy32"] + (["c"] if c_available() else [])


def resolve_backend(backend: str) -> str:
    """The concrete backend for a name (``"auto"`` -> ``"c"`` or ``"numpy32"``)."""
    if backend not in BACKENDS:
        raise LlampcInputError(f"unknown bank backend {backend!r}; known: {', '.join(BACKENDS)}")
    if backend == "auto":
        return "c" if c_available() else "numpy32"
    if backend == "numpy":
        return "numpy64"
    if backend == "c" and not c_available():
        raise LlampcInputError(f"bank backend 'c' is not available (compiled module failed to import: "
                               f"{C_IMPORT_ERROR}); use 'auto' or 'numpy32'")
    return backend


def _check_inputs(x_prev, u_prev, x_obs, dt):
    x_prev = np.asarray(x_prev, dtype=np.float64)
    u_prev = np.asarray(u_prev, dtype=np.float64)
    x_obs = np.asarray(x_obs, dtype=np.float64)
    if x_prev.shape != (6,) or x_obs.shape != (6,) or u_prev.shape != (2,):
        raise LlampcInputError(f"bank step needs x_prev (6,), u_prev (2,), x_obs (6,); got "
                               f"{x_prev.shape}, {u_prev.shape}, {x_obs.shape}")
    if not (dt > 0 and math.isfinite(dt)):
        raise LlampcInputError(f"bank step needs dt > 0, got {dt!r}")
    return x_prev, u_prev, x_obs


class BankKernel(ABC):
    """Errors of a group of models that share one structure (see the module docstring)."""

    name: str = "?"
    """Backend and precision, e.g. ``"c-float32"``."""
    dtype: np.dtype = np.dtype(np.float64)
    """dtype of the returned errors."""

    def __init__(self, theta: np.ndarray, structure: str, consts: np.ndarray, weights, substeps: int = 1):
        if structure not in MODELS:
            raise LlampcInputError(f"unknown model structure {structure!r}; known: {', '.join(MODELS)}")
        check_value("substeps", substeps, integer(1))
        self.n = int(theta.shape[0])
        self.structure = structure
        self.weights = weights_array(weights)
        self.substeps = int(substeps)
        self.consts = np.asarray(consts, np.float64)

    @abstractmethod
    def errors(self, x_prev: np.ndarray, u_prev: np.ndarray, dobs: np.ndarray, dt: float,
               out: np.ndarray) -> None:
        """Write the ``(n,)`` errors into ``out`` (inputs already validated, float64;
        ``dobs = x_obs - x_prev``)."""

    def set_rows(self, rows: np.ndarray, theta: np.ndarray) -> None:
        """Give models ``rows (m,)`` the parameters ``theta (m, 8)`` (bank refinement): the kernel's
        own copy of ``theta`` follows the bank. Backends with such a copy override it."""
        raise LlampcInputError(f"the {self.name} kernel cannot replace models")

    def step(self, x_prev, u_prev, x_obs, dt: float, out: np.ndarray | None = None) -> np.ndarray:
        """Weighted squared one-step errors ``(n,)`` of the models (``out``: optional destination)."""
        x_prev, u_prev, x_obs = _check_inputs(x_prev, u_prev, x_obs, dt)
        if out is None:
            out = np.empty(self.n, self.dtype)
        dobs = x_obs - x_prev
        dobs[2] = math.remainder(dobs[2], TWO_PI)  # heading wrapped by the observer between steps
        self.errors(x_prev, u_prev, dobs, float(dt), out)
        return out


class NumpyKernel(BankKernel):
    """numpy kernel in float64 (reference) or float32, any registered structure.

    Uses :func:`llampc.vehicle.rk4` on the structure's right-hand side evaluated with
    :data:`llampc.vehicle.dynamics.NUMPY_OPS` in the kernel's dtype. ``theta`` is stored as
    ``(8, n)`` rows (struct of arrays) so every parameter is a contiguous vector.
    """

    def __init__(self, theta, structure, consts, weights, substeps=1, dtype=np.float64):
        super().__init__(theta, structure, consts, weights, substeps)
        self.dtype = np.dtype(dtype)
        self.name = f"numpy-{self.dtype.name}"
        with np.errstate(over="ignore"):
            self._soa = np.ascontiguousarray(np.asarray(theta, np.float64).T, dtype=self.dtype)
        self._bad = ~np.all(np.isfinite(self._soa), axis=0)  # float32 overflow of huge parameters
        self._c = self.consts.astype(self.dtype)
        rhs = MODELS[structure].rhs
        self._f = lambda x, u, th, c: rhs(x, u, th, c, NUMPY_OPS)

    def set_rows(self, rows, theta):
        with np.errstate(over="ignore"):
            self._soa[:, rows] = np.asarray(theta, np.float64).T.astype(self.dtype)
        self._bad[rows] = ~np.all(np.isfinite(self._soa[:, rows]), axis=0)

    def errors(self, x_prev, u_prev, dobs, dt, out):
        dt_ = self.dtype.type
        x0 = x_prev.copy()
        x0[:2] = 0.0
        if self.dtype != np.float64:
            x0[2] = math.remainder(x0[2], TWO_PI)
        x0 = x0.astype(self.dtype)
        with np.errstate(all="ignore"):
            xn = rk4(self._f, x0, u_prev.astype(self.dtype), self._soa.T, self._c, dt_(dt), self.substeps)
            r = (xn - x0) - dobs.astype(self.dtype)
            np.einsum("ij,ij,j->i", r, r, self.weights.astype(self.dtype), out=out)
        if self._bad.any():
            out[self._bad] = np.inf


class CKernel(BankKernel):
    """Compiled float32 kernel for the ``"dynamic"`` structure (OpenMP threads, SIMD math).

    ``threads`` worker threads (OpenMP, chunks of 1024 models split statically) for banks of at
    least 2048 models; below, one thread. On an oversubscribed machine (more runnable processes
    than cores) a fork-join step waits for a descheduled worker: ``threads=1`` is then faster
    (``benchmarks/bench_bank.py`` shows both side by side).
    """

    dtype = np.dtype(np.float32)

    def __init__(self, theta, structure, consts, weights, substeps=1, threads: int = 2):
        if _bank_c is None:
            raise LlampcInputError(f"the compiled bank kernel is not available: {C_IMPORT_ERROR}")
        if structure != "dynamic":
            raise LlampcInputError(f"the C kernel implements the 'dynamic' structure only, not {structure!r}")
        super().__init__(theta, structure, consts, weights, substeps)
        check_value("threads", threads, integer(1))
        self.threads = int(threads)
        self.name = "c-float32"
        with np.errstate(over="ignore"):
            self._soa = np.ascontiguousarray(np.asarray(theta, np.float64).T, dtype=np.float32)
        self._bad = ~np.all(np.isfinite(self._soa), axis=0)
        self._consts = tuple(float(v) for v in self.consts)
        self._w = tuple(float(v) for v in self.weights)

        self._any_bad = bool(self._bad.any())
        self.compare_threads = self.threads if self.n >= COMPARE_PARALLEL_MIN_MODELS else 1
        """Threads of :meth:`window_from_prediction` (a memory pass: one thread below
        :data:`COMPARE_PARALLEL_MIN_MODELS` models, where waking a second one costs more than it saves)."""
        self._mod = _bank_c  # the compiled module (benchmarks swap in another build side by side)

    def set_rows(self, rows, theta):
        with np.errstate(over="ignore"):
            self._soa[:, rows] = np.asarray(theta, np.float64).T.astype(np.float32)
        self._bad[rows] = ~np.all(np.isfinite(self._soa[:, rows]), axis=0)
        self._any_bad = bool(self._bad.any())

    def _args(self, x_prev, u_prev, dobs, dt):
        return (self._soa, self.n, self._consts, tuple(x_prev[2:].tolist()), tuple(u_prev.tolist()),
                tuple(dobs.tolist()), self._w, dt, self.substeps, self.threads)

    def errors(self, x_prev, u_prev, dobs, dt, out):
        if out.dtype != np.float32 or not out.flags.c_contiguous or out.shape != (self.n,):
            raise LlampcInputError(f"C kernel output must be a contiguous float32 ({self.n},) array")
        self._mod.step_dynamic(*self._args(x_prev, u_prev, dobs, dt), out)
        if self._any_bad:
            out[self._bad] = np.inf

    @property
    def fused_window(self) -> bool:
        """Whether :meth:`window_step` can run (no parameter overflowed float32)."""
        return not self._any_bad

    def window_step(self, x_prev, u_prev, x_obs, dt, row, wsum, bad, subtract_old: bool,
                    topk_out: np.ndarray | None = None, recent: tuple | None = None) -> tuple:
        """Errors and look-back window bookkeeping in one pass (used by :class:`~llampc.adaptation.LookBack`).

        ``row`` (n,) float32: the ring row, on entry the errors leaving the window (subtracted from
        ``wsum`` when ``subtract_old``; ``+inf`` ones decrement ``bad`` instead), on return the new
        errors (non-finite -> ``+inf``, counted in ``bad``, not added to ``wsum``). ``wsum`` (n,)
        float64 running sum, ``bad`` (n,) int32 non-finite counts, both updated in place. Inputs
        validated and finite (float64). Returns ``(argmin of wsum over models with bad == 0, or -1;
        number of non-finite new errors)``. With ``topk_out`` (contiguous int64 ``(k,)``, ``1 <= k <= n``)
        the same pass also writes :func:`topk` ``(wsum, k, bad)`` of the updated sums there and a third
        value, how many of them are valid. With ``recent = (ring, rows, out)`` (``ring`` the contiguous
        float32 ``(W, n)`` ring that holds ``row``, ``rows`` a tuple of 1..64 indices of its older rows,
        newest first, ``out`` contiguous int64 ``(k2,)``) it also writes :func:`topk` ``(e, k2)`` of the
        recent sums ``e = row + ring[rows[0]] + ...`` (float64, in that order: the look-back's
        :meth:`~llampc.adaptation.LookBack.recent_errors`) to ``out`` and returns a fourth value, how
        many (the third is then 0 without ``topk_out``).
        """
        dobs = x_obs - x_prev
        dobs[2] = math.remainder(dobs[2], TWO_PI)
        a = self._args(x_prev, u_prev, dobs, float(dt))
        if topk_out is None and recent is None:
            return self._mod.lookback_dynamic(*a, row, wsum, bad, bool(subtract_old))
        return self._mod.lookback_dynamic(*a, row, wsum, bad, bool(subtract_old), topk_out, recent)

    # -- preparation phase (LookBack.prepare): the prediction split from the comparison -------------
    def prediction_buffer(self) -> np.ndarray:
        """A new buffer for :meth:`predict`: float32 ``(ceil(n / 1024), 6, 1024)`` (model ``j``, state
        component ``i`` at ``[j // 1024, i, j % 1024]``; 24 bytes per model, 24 MB at ``n = 10^6``)."""
        return np.empty(((self.n + 1023) // 1024, 6, 1024), np.float32)

    def predict(self, x_prev, u_prev, dt, pred: np.ndarray) -> None:
        """The RK4 increments ``f_j(x_prev, u_prev) - x_prev`` of every model into ``pred`` (from
        :meth:`prediction_buffer`), float32: the first half of :meth:`window_step`, which does not need
        the observation. ``x_prev (6,)``, ``u_prev (2,)`` validated and finite (float64). Releases the
        GIL (OpenMP threads inside)."""
        self._mod.predict_dynamic(self._soa, self.n, self._consts, tuple(x_prev[2:].tolist()),
                                  tuple(u_prev.tolist()), self._w, float(dt), self.substeps, self.threads, pred)

    def window_from_prediction(self, pred, x_prev, x_obs, row, wsum, bad, subtract_old: bool,
                               topk_out: np.ndarray | None = None, recent: tuple | None = None) -> tuple:
        """:meth:`window_step` with the increments :meth:`predict` stored in ``pred`` for this ``x_prev``
        (and the ``u_prev`` of the sample): the errors against ``x_obs - x_prev`` by the same float32
        arithmetic, so bit-identical errors, sums, argmin and top-K; same arguments and return value."""
        dobs = x_obs - x_prev
        dobs[2] = math.remainder(dobs[2], TWO_PI)
        a = (pred, self.n, tuple(dobs.tolist()), self._w, self.compare_threads, row, wsum, bad, bool(subtract_old))
        if topk_out is None and recent is None:
            return self._mod.window_pred_dynamic(*a)
        return self._mod.window_pred_dynamic(*a, topk_out, recent)


class GroupedKernel(BankKernel):
    """The kernel of a whole bank: one sub-kernel per structure group, errors scattered into ``(N,)``."""

    def __init__(self, bank, weights, backend: str = "auto", substeps: int = 1, threads: int = 2):
        self.backend = resolve_backend(backend)
        self.n = bank.n
        self.weights = weights_array(weights)
        self.substeps = substeps
        self.parts: list[tuple[slice | np.ndarray, BankKernel]] = []
        for name, idx in bank.groups():
            sel = slice(None) if idx.size == bank.n else (
                slice(int(idx[0]), int(idx[-1]) + 1) if idx[-1] - idx[0] + 1 == idx.size else idx)
            th = bank.theta[sel]
            if self.backend == "c" and name == "dynamic":
                k = CKernel(th, name, bank.consts, weights, substeps, threads)
            elif self.backend == "numpy64":
                k = NumpyKernel(th, name, bank.consts, weights, substeps, np.float64)
            else:
                k = NumpyKernel(th, name, bank.consts, weights, substeps, np.float32)
            self.parts.append((sel, k))
        dts = {k.dtype for _, k in self.parts}
        self.dtype = np.dtype(np.float64) if np.dtype(np.float64) in dts else np.dtype(np.float32)
        self.name = "+".join(dict.fromkeys(k.name for _, k in self.parts))

    def set_rows(self, rows, theta):
        if len(self.parts) != 1:
            raise LlampcInputError("bank refinement needs a bank of one model structure")
        self.parts[0][1].set_rows(rows, theta)

    def errors(self, x_prev, u_prev, dobs, dt, out):
        if len(self.parts) == 1 and out.dtype == self.parts[0][1].dtype and out.flags.c_contiguous:
            self.parts[0][1].errors(x_prev, u_prev, dobs, dt, out)
            return
        for sel, k in self.parts:
            if isinstance(sel, slice) and out.dtype == k.dtype and out[sel].flags.c_contiguous:
                k.errors(x_prev, u_prev, dobs, dt, out[sel])
            else:
                tmp = np.empty(k.n, k.dtype)
                k.errors(x_prev, u_prev, dobs, dt, tmp)
                out[sel] = tmp


def topk_numpy(e: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` smallest finite values of ``e`` ``(n,)``, in the order (value, index).

    Non-finite values never appear (fewer than ``k`` come back when fewer are finite). Ties at the
    ``k``-th value keep the lowest indices (``np.argpartition`` alone picks arbitrary ones). The
    reference of :func:`topk` and its fallback without the compiled module. Returns int64.
    """
    n = e.size
    k = min(int(k), n)
    if k <= 0:
        return np.zeros(0, np.int64)
    if k < n:
        idx = np.argpartition(e, k - 1)[:k]
        v = e[idx].max()
        if math.isfinite(v) and np.count_nonzero(e <= v) > k:  # ties beyond the k-th: lowest indices
            lt = np.flatnonzero(e < v)
            idx = np.concatenate((lt, np.flatnonzero(e == v)[: k - lt.size]))
    else:
        idx = np.arange(n)
    idx = idx[np.lexsort((idx, e[idx]))]
    return idx[np.isfinite(e[idx])].astype(np.int64, copy=False)


def topk(e: np.ndarray, k: int, bad: np.ndarray | None = None, threads: int = 1) -> np.ndarray:
    """The compiled top-K of :func:`topk_numpy` (exactly the same indices, same order).

    ``e`` ``(n,)`` contiguous float64; ``bad`` optional ``(n,)`` contiguous int32: models with
    ``bad != 0`` are left out as if their value were ``+inf``; ``threads`` OpenMP threads (chunks of
    1024 models, one bounded heap of ``k`` per thread). Falls back to :func:`topk_numpy` when the
    compiled module is missing. Returns int64 ``(m,)``, ``m <= min(k, n)``.
    """
    check_value("topk: k", k, integer(1))
    if (not isinstance(e, np.ndarray) or e.dtype != np.float64 or e.ndim != 1 or not e.flags.c_contiguous):
        raise LlampcInputError("topk needs e as a contiguous 1-D float64 array")
    if bad is not None and (not isinstance(bad, np.ndarray) or bad.dtype != np.int32 or bad.shape != e.shape
                            or not bad.flags.c_contiguous):
        raise LlampcInputError(f"topk needs bad as a contiguous int32 array of shape {e.shape}")
    if _bank_c is None:
        if bad is not None:
            e = np.where(bad != 0, np.inf, e)
        return topk_numpy(e, k)
    out = np.empty(min(int(k), e.size), np.int64)
    m = _bank_c.topk_f64(e, bad, int(k), int(threads), out)
    return out[:m]


def make_kernel(bank, weights=(1, 1, 1, 1, 1, 1), backend: str = "auto", substeps: int = 1,
                threads: int = 2) -> GroupedKernel:
    """The kernel computing the errors of all models of ``bank`` (see the module docstring)."""
    return GroupedKernel(bank, weights, backend, substeps, threads)


__all__ = ["BACKENDS", "BankKernel", "CKernel", "GroupedKernel", "NumpyKernel", "available_backends",
           "c_available", "c_build_info", "make_kernel", "resolve_backend", "topk", "topk_numpy"]
