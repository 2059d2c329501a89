"""What a bank-kernel backend provides beyond the errors, and the weights every backend takes.

Every backend implements :class:`~llampc.adaptation.kernels.BankKernel` (the errors of its models,
``step``/``errors``). Two capabilities are optional; :class:`~llampc.adaptation.LookBack` uses them
when the whole bank is one kernel that has them, and its numpy window bookkeeping otherwise:

* :class:`WindowKernel`: errors, window bookkeeping, argmin and top-K in one pass
  (:meth:`WindowKernel.window_step`);
* :class:`PredictionKernel` (a :class:`WindowKernel` too): that pass split into a preparation phase,
  the prediction from ``(x_prev, u_prev)`` before the observation arrives
  (:meth:`PredictionKernel.predict`), and the comparison with it
  (:meth:`PredictionKernel.window_from_prediction`).

The compiled :class:`~llampc.adaptation.kernels.CKernel` has both. A backend (a GPU one) that
implements them must give bit for bit what its own ``errors`` followed by the look-back's numpy
bookkeeping give (``tests/adaptation/test_lookback.py`` and ``test_prepare.py`` check the C kernel).

Arrays are numpy arrays owned by the look-back, in host memory, C-contiguous; ``n`` is the number of
models of the kernel. ``x_prev``, ``u_prev``, ``x_obs`` are validated, finite float64 arrays of
shape ``(6,)``, ``(2,)``, ``(6,)``; ``dt`` is a float > 0.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ...errors import LlampcInputError

WEIGHTS_RULE = "must be 6 finite weights >= 0, not all 0, for [x, y, psi, vx, vy, omega]"
"""What :func:`check_weights` requires."""


def check_weights(v) -> str | None:
    """Settings check of the 6 weights of the squared error per state component (``None``: valid)."""
    try:
        w = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        return WEIGHTS_RULE
    if w.shape != (6,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
        return WEIGHTS_RULE
    return None


def weights_array(weights) -> np.ndarray:
    """The weights as a float64 ``(6,)`` array; :class:`~llampc.errors.LlampcInputError` if invalid."""
    msg = check_weights(weights)
    if msg:
        raise LlampcInputError(f"weights = {weights!r}: {msg}")
    return np.asarray(weights, dtype=np.float64)


@runtime_checkable
class WindowKernel(Protocol):
    """A kernel that computes the errors and the look-back window's bookkeeping in one pass."""

    @property
    def fused_window(self) -> bool:
        """Whether :meth:`window_step` can run for this bank now (the C kernel: False when a parameter
        overflowed float32); when False the look-back uses the plain errors."""

    def window_step(self, x_prev: np.ndarray, u_prev: np.ndarray, x_obs: np.ndarray, dt: float,
                    row: np.ndarray, wsum: np.ndarray, bad: np.ndarray, subtract_old: bool,
                    topk_out: np.ndarray | None = None) -> tuple:
        """One look-back step: the errors of every model and the window sums, in place.

        ``row`` ``(n,)`` of the kernel's ``dtype``: on entry the errors leaving the window (when
        ``subtract_old``: finite ones are subtracted from ``wsum``, ``+inf`` ones decrement ``bad``),
        on return the new errors (non-finite stored as ``+inf`` and counted in ``bad``, finite ones
        added to ``wsum``). ``wsum`` ``(n,)`` float64 running sums, ``bad`` ``(n,)`` int32 non-finite
        counts. Returns ``(best, n_bad)``: the index of the smallest ``wsum`` among models with
        ``bad == 0`` (lowest index on ties, -1 if none) and the number of non-finite new errors.
        With ``topk_out`` (int64 ``(k,)``, ``1 <= k <= n``) also the top-``k`` of the updated sums
        (:func:`~llampc.adaptation.kernels.topk` ``(wsum, k, bad)``) into it and a third value, how
        many of them are valid.
        """


@runtime_checkable
class PredictionKernel(WindowKernel, Protocol):
    """A :class:`WindowKernel` whose pass splits into a prediction and a comparison."""

    def prediction_buffer(self) -> np.ndarray:
        """A new buffer for :meth:`predict` (layout the backend's own; C: float32 ``(ceil(n / 1024),
        6, 1024)``, model ``j``, component ``i`` at ``[j // 1024, i, j % 1024]``)."""

    def predict(self, x_prev: np.ndarray, u_prev: np.ndarray, dt: float, pred: np.ndarray) -> None:
        """The one-step increments ``f_j(x_prev, u_prev) - x_prev`` of every model into ``pred``."""

    def window_from_prediction(self, pred: np.ndarray, x_prev: np.ndarray, x_obs: np.ndarray,
                               row: np.ndarray, wsum: np.ndarray, bad: np.ndarray, subtract_old: bool,
                               topk_out: np.ndarray | None = None) -> tuple:
        """:meth:`WindowKernel.window_step` from the increments :meth:`predict` stored in ``pred`` for
        this ``x_prev`` (and the sample's ``u_prev``): the same arguments, results bit for bit and
        return value."""


__all__ = ["WEIGHTS_RULE", "PredictionKernel", "WindowKernel", "check_weights", "weights_array"]
