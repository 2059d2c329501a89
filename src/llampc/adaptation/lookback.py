"""Look-back model selection (paper, Sec. III-B, eqs. (3)-(5)).

Every step, the bank kernel gives the one-step prediction error ``e_k^j`` of all ``N`` models;
:class:`LookBack` keeps the sliding sum over the last ``W`` accepted samples,
``E_k^j = sum_{i<W} e_{k-i}^j``, and returns ``argmin_j E_k^j`` once ``W`` samples have been seen
(``None`` before: the controller uses its nominal model).

Memory and cost
---------------
An exact sliding window has to subtract the error that leaves it, so the errors of the last ``W``
steps are stored: a ring buffer of ``W x N`` values in the kernel's dtype (float32 for the C and
numpy32 backends: 40 MB at ``N = 10^6, W = 10``) plus the running sum ``(N,)`` in float64. This is
the honest minimum for an exact window (the paper's "O(N)" would need an exponential forgetting
window instead). Each step costs ``O(N)``: subtract the leaving row, add the new one, argmin; the
float64 sum is re-synchronised from the ring every ``resync_every`` steps (``O(N W)``, amortised
negligible) so rounding cannot accumulate over a long race.

Preparation phase (latency hiding)
----------------------------------
The bank's prediction ``f_j(x_{k-1}, u_{k-1})`` does not need the new observation ``x_k``: with the C
kernel, :meth:`LookBack.prepare` ``(x_{k-1}, u_{k-1})`` starts it on a background thread (one
persistent worker per LookBack, started on the first ``prepare``; the C call releases the GIL, OpenMP
threads inside) as soon as ``u_{k-1}`` is known, while the plant moves. :meth:`LookBack.update` with
bitwise the same ``x_prev`` and ``u_prev`` then waits for it and only compares the stored increments
with ``x_k`` (errors, window bookkeeping, argmin, top-K: one memory pass); any other update (no
prepare, other inputs, a failed prediction, a rejected sample, a reset in between) takes the fused
path. Both paths give bit-identical results (the same float32 arithmetic). The computation per step is
the same; only the feedback latency shrinks. Memory: the stored increments, ``6 N`` float32 (24 MB at
``N = 10^6``), allocated on the first ``prepare``. ``prepare`` waits until the worker is inside the
C call (it needs the GIL for a few microseconds to get there; without the wait it would get it only
when the caller next blocks, up to Python's switch interval of 5 ms later), at most
:data:`PREPARE_START_WAIT_S`, ~0.15-0.2 ms in the closed loop here. A pending prediction competes for
the cores with whatever the caller does meanwhile. ``prepare_ahead="auto"`` (the default) prepares
from :data:`PREPARE_AUTO_MIN_MODELS` models on, where it pays.

Non-finite values
-----------------
* An error that is NaN or inf (a model that diverged) is stored as ``+inf``; the model is excluded
  (never selected, never in :meth:`LookBack.best_k`) while that value is inside the window, and
  comes back once it has left (a per-model count of non-finite entries is kept; the running sum
  only holds the finite ones).
* A sample whose ``x_prev``, ``u_prev`` or ``x_obs`` is not finite is *rejected*: nothing is added,
  :attr:`LookBack.last_rejected` is set, :attr:`LookBack.n_rejected` counts them, and ``update``
  returns the previous selection.
"""

from __future__ import annotations

import math
import queue
import threading
import weakref

import numpy as np

from ..errors import LlampcInputError
from .bank import ModelBank
from .kernels import make_kernel, topk, topk_numpy

DEFAULT_WINDOW = 10
"""Look-back window ``W`` [steps]: the paper's 0.2 s at Ts = 0.02 s."""

PREPARE_AUTO_MIN_MODELS = 30000
"""Bank size from which ``prepare_ahead="auto"`` prepares: ``llampc bench`` (ETHZ, 2 cores), median
step with / without: N = 2e4 2.01 / 2.02 ms (no gain: the hand-off to the worker and the comparison
pass cost what the prediction saves), 5e4 2.02 / 2.39, 1e5 2.29 / 3.15, 1e6 6.1 / 16.0 ms."""

PREPARE_START_WAIT_S = 5e-4
"""Longest wait [s] in :meth:`LookBack.prepare` for the worker thread to pick the prediction up."""

DEFAULT_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
"""Default weights of the squared error per state component ``[x, y, psi, vx, vy, omega]``: the
paper's plain ``||x_k - f(x_{k-1}, u_{k-1})||^2`` (SI units).

Chosen by ``benchmarks/study_lookback.py``: against ``[0, 0, 0, 1, 1, 0.01]`` (velocities and a
yaw rate scaled by 0.1 s) and the inverse variance of the bank's one-step errors per component,
no weighting was better beyond the seed-to-seed spread (mean |mu error| after settling
0.020 / 0.019 / 0.019, worst over 6 seeds 0.5 s after the drop 0.015 / 0.049 / 0.021 with the
default bounds), so the simplest one stays. In SI units the yaw-rate error dominates (its one-step
error is ~20x the velocities'; the positions' are ``dt/2`` times the velocities'), which makes
``[0, 0, 0, 1, 1, 1]`` give the same selections."""


class _Job:
    """One background prediction: ``fn(*args)`` on the worker; ``error`` set when it raised."""

    __slots__ = ("fn", "args", "key", "started", "done", "error")

    def __init__(self, fn, args, key):
        self.fn, self.args, self.key = fn, args, key
        self.started = threading.Event()
        self.done = threading.Event()
        self.error: BaseException | None = None


def _worker_loop(q: "queue.SimpleQueue") -> None:
    # module-level with only the queue: the thread holds no reference to its LookBack (garbage collection)
    while True:
        job = q.get()
        if job is None:
            return
        try:
            job.started.set()
            job.fn(*job.args)
        except BaseException as exc:  # noqa: BLE001 - stored, the prediction is then never used
            job.error = exc
        finally:
            job.args = None
            job.done.set()


class _Worker:
    """A persistent daemon thread running :class:`_Job` s one after the other."""

    def __init__(self):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.thread = threading.Thread(target=_worker_loop, args=(self._q,), daemon=True,
                                       name="llampc-lookback-prepare")
        self.thread.start()

    def submit(self, job: _Job) -> None:
        self._q.put(job)

    def close(self) -> None:
        """Stop the thread (after the job it runs) and join it."""
        self._q.put(None)
        if self.thread is not threading.current_thread():
            self.thread.join()


class LookBack:
    """Sliding-window selection of the best model of a bank.

    Parameters
    ----------
    bank : the :class:`~llampc.adaptation.ModelBank`.
    window : ``W`` >= 1 [steps].
    weights : 6 weights of the squared error per state component (default :data:`DEFAULT_WEIGHTS`).
    backend : kernel backend (``"auto"``, ``"c"``, ``"numpy32"``, ``"numpy64"``, see
        :mod:`llampc.adaptation.kernels`); :attr:`backend_name` says which one runs.
    dt : sampling period [s] of ``update`` calls (default 0.02).
    substeps : RK4 sub-steps of the prediction (must match the MPC's prediction model; default 1).
    threads : threads of the C kernel.
    resync_every : steps between exact recomputations of the running sum from the ring.
    prepare_ahead : whether a controller should call :meth:`prepare` after each step (read by
        :class:`~llampc.control.LLAController`): True, False (the fused path only) or ``"auto"``
        (default): True from :data:`PREPARE_AUTO_MIN_MODELS` models on with the C kernel. The
        resolved value is :attr:`prepare_ahead`. :meth:`prepare` itself works either way.
    """

    def __init__(self, bank: ModelBank, window: int = DEFAULT_WINDOW, weights=DEFAULT_WEIGHTS,
                 backend: str = "auto", dt: float = 0.02, substeps: int = 1, threads: int = 2,
                 resync_every: int = 1000, prepare_ahead: bool | str = "auto"):
        if not isinstance(bank, ModelBank):
            raise LlampcInputError(f"LookBack needs a ModelBank, got {type(bank).__name__}")
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
            raise LlampcInputError(f"LookBack window must be an integer >= 1, got {window!r}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise LlampcInputError(f"LookBack dt must be > 0, got {dt!r}")
        if isinstance(resync_every, bool) or not isinstance(resync_every, (int, np.integer)) or resync_every < 1:
            raise LlampcInputError(f"LookBack resync_every must be an integer >= 1, got {resync_every!r}")
        if not (isinstance(prepare_ahead, (bool, np.bool_)) or prepare_ahead == "auto"):
            raise LlampcInputError(f"LookBack prepare_ahead must be true, false or 'auto', got {prepare_ahead!r}")
        self._prepare_setting = prepare_ahead
        self.bank = bank
        self.window = int(window)
        self.dt = float(dt)
        self.resync_every = int(resync_every)
        self.kernel = make_kernel(bank, weights, backend, substeps, threads)
        self.weights = self.kernel.weights
        n = bank.n
        self._ring = np.zeros((self.window, n), self.kernel.dtype)
        self._row_bad = np.zeros(self.window, bool)
        self._sum = np.zeros(n, np.float64)
        self._bad = np.zeros(n, np.int32)
        parts = getattr(self.kernel, "parts", ())
        ck = parts[0][1] if len(parts) == 1 else None
        # one compiled pass for errors + window bookkeeping + argmin when the whole bank is one C kernel
        self._fused = ck if getattr(ck, "fused_window", False) else None
        # best_k in C (bounded heaps, exact same result as the numpy path) with the C backend
        self._c_topk = self.kernel.backend == "c"
        self.prepare_ahead = bool(self._fused is not None and bank.n >= PREPARE_AUTO_MIN_MODELS
                                  if self._prepare_setting == "auto" else self._prepare_setting)
        """Whether the controller prepares the next step's prediction (see ``prepare_ahead`` above)."""
        self._threads = int(threads)
        # best_k fused into the window pass: after a first best_k(k), each fused update also computes the
        # top-k of the new sums (exact, the same as topk) and best_k(k) of that step returns it
        self._k_hint: int | None = None
        self._topk_buf: np.ndarray | None = None
        # preparation phase: the worker thread (lazily started), the increments buffer, the pending job
        self._worker: _Worker | None = None
        self._worker_final = None
        self._pred: np.ndarray | None = None
        self._job: _Job | None = None
        self.reset()

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget all samples (the window starts empty); a pending prediction is waited for and
        dropped, and the background worker thread (if any) is stopped (the next :meth:`prepare`
        starts a new one)."""
        self._stop_worker()
        self._ring[...] = 0
        self._row_bad[:] = False
        self._sum[:] = 0.0
        self._bad[:] = 0
        self._pos = 0
        self.count = 0
        """Accepted samples since the last reset."""
        self.n_rejected = 0
        """Samples rejected for a non-finite state or input."""
        self.n_prepared = 0
        """Updates since the last reset that used a prepared prediction (the others: the fused path)."""
        self.last_rejected = False
        """Whether the last ``update`` rejected its sample."""
        self.best: int | None = None
        """Index of the selected model (``None`` before ``W`` samples or when all are excluded)."""
        self._topk_cache: np.ndarray | None = None  # the fused top-k of the current sums (or None)

    @property
    def backend_name(self) -> str:
        """The kernel that runs, e.g. ``"c-float32"`` or ``"numpy-float32"``."""
        return self.kernel.name

    @property
    def ready(self) -> bool:
        """Whether ``W`` samples have been accepted (a model is selected from now on)."""
        return self.count >= self.window

    @property
    def window_errors(self) -> np.ndarray:
        """``E^j`` over the samples in the window, ``(N,)`` float64; ``+inf`` for excluded models."""
        e = self._sum.copy()
        e[self._bad > 0] = np.inf
        return e

    # -- preparation phase ---------------------------------------------------------------------
    @property
    def can_prepare(self) -> bool:
        """Whether :meth:`prepare` runs a background prediction (the fused C window is in use)."""
        return self._fused is not None

    def prepare(self, x_prev, u_prev) -> bool:
        """Start the bank's prediction from ``x_prev (6,)`` with ``u_prev (2,)`` on the background
        thread and return at once (see the module docstring); the next :meth:`update` with
        bitwise the same ``x_prev`` and ``u_prev`` uses it. Returns whether a prediction was started
        (False without the fused C kernel or for non-finite inputs: nothing to prepare). A prediction
        still pending from an earlier call is waited for and dropped first."""
        self._drop_prepared()
        if self._fused is None:
            return False
        x_prev = np.array(x_prev, np.float64)
        u_prev = np.array(u_prev, np.float64)
        if x_prev.shape != (6,) or u_prev.shape != (2,):
            raise LlampcInputError(f"LookBack.prepare needs x_prev (6,), u_prev (2,); got "
                                   f"{x_prev.shape}, {u_prev.shape}")
        if not (np.all(np.isfinite(x_prev)) and np.all(np.isfinite(u_prev))):
            return False
        if self._pred is None:
            self._pred = self._fused.prediction_buffer()
        if self._worker is None:
            self._worker = _Worker()
            self._worker_final = weakref.finalize(self, self._worker.close)
        job = _Job(self._fused.predict, (x_prev, u_prev, self.dt, self._pred),
                   (x_prev.tobytes(), u_prev.tobytes()))
        self._job = job
        self._worker.submit(job)
        # Hand the GIL to the worker until it is inside the kernel (which releases the GIL): otherwise it
        # may only start when this thread next blocks, up to Python's switch interval (5 ms) later.
        # Bounded: on a loaded machine the worker may not get a core soon (7 ms seen at N = 1e6).
        job.started.wait(PREPARE_START_WAIT_S)
        return True

    def finish_prepare(self) -> None:
        """Wait for a pending prediction to finish (it stays available to the next :meth:`update`)."""
        if self._job is not None:
            self._job.done.wait()

    def _take_prepared(self, x_prev: np.ndarray, u_prev: np.ndarray) -> bool:
        """Wait for the pending prediction and consume it; whether it is a valid one of these inputs."""
        job, self._job = self._job, None
        if job is None:
            return False
        job.done.wait()
        return job.error is None and job.key == (x_prev.tobytes(), u_prev.tobytes())

    def _drop_prepared(self) -> None:
        job, self._job = self._job, None
        if job is not None:
            job.done.wait()  # the buffer must not be written while another prediction or a reset uses it

    def _stop_worker(self) -> None:
        self._drop_prepared()
        if self._worker is not None:
            self._worker_final.detach()
            self._worker.close()
            self._worker = None
            self._worker_final = None

    # -- update --------------------------------------------------------------------------------
    def update(self, x_prev, u_prev, x_obs) -> int | None:
        """Add the sample ``(x_prev, u_prev) -> x_obs`` and return the selected model index or None."""
        x_prev = np.asarray(x_prev, np.float64)
        u_prev = np.asarray(u_prev, np.float64)
        x_obs = np.asarray(x_obs, np.float64)
        if x_prev.shape != (6,) or u_prev.shape != (2,) or x_obs.shape != (6,):
            raise LlampcInputError(f"LookBack.update needs x_prev (6,), u_prev (2,), x_obs (6,); got "
                                   f"{x_prev.shape}, {u_prev.shape}, {x_obs.shape}")
        prepared = self._take_prepared(x_prev, u_prev) if self._job is not None else False
        if not (np.all(np.isfinite(x_prev)) and np.all(np.isfinite(u_prev)) and np.all(np.isfinite(x_obs))):
            self.last_rejected = True
            self.n_rejected += 1
            return self.best
        self.last_rejected = False
        slot = self._pos
        row = self._ring[slot]
        if self._fused is not None:
            return self._update_fused(x_prev, u_prev, x_obs, slot, row, prepared)
        if self.count >= self.window:  # the oldest sample leaves the window
            if self._row_bad[slot]:
                fin = np.isfinite(row)
                self._sum -= np.where(fin, row, 0.0)
                self._bad -= ~fin
            else:
                np.subtract(self._sum, row, out=self._sum)
        self.kernel.step(x_prev, u_prev, x_obs, self.dt, out=row)
        total = float(np.sum(row, dtype=np.float64))
        if math.isfinite(total):  # all finite (a sum of finite float32 cannot overflow float64)
            self._sum += row
            self._row_bad[slot] = False
        else:
            fin = np.isfinite(row)
            row[~fin] = np.inf
            self._sum += np.where(fin, row, 0.0)
            self._bad += ~fin
            self._row_bad[slot] = True
        self._pos = (slot + 1) % self.window
        self.count += 1
        if self.count % self.resync_every == 0:
            self._resync()
        self.best = self._select() if self.count >= self.window else None
        return self.best

    def _update_fused(self, x_prev, u_prev, x_obs, slot, row, prepared=False) -> int | None:
        self._topk_cache = None
        ready_after = self.count + 1 >= self.window
        tk = self._topk_buf if self._k_hint is not None and ready_after else None
        if prepared:  # the errors from the prediction prepare() stored (bit-identical to window_step)
            self.n_prepared += 1
            r = self._fused.window_from_prediction(self._pred, x_prev, x_obs, row, self._sum, self._bad,
                                                   self.count >= self.window, tk)
        else:
            r = self._fused.window_step(x_prev, u_prev, x_obs, self.dt, row, self._sum, self._bad,
                                        self.count >= self.window, tk)
        if tk is not None:
            idx, nbad, m = r
            cache = tk[:m].copy()
        else:
            idx, nbad = r
            cache = None
        self._row_bad[slot] = nbad > 0
        self._pos = (slot + 1) % self.window
        self.count += 1
        if self.count % self.resync_every == 0:
            self._resync()  # the sums change at rounding level: the fused top-k no longer applies
            idx = self._select()
            idx = -1 if idx is None else idx
            cache = None
        self._topk_cache = cache
        self.best = (idx if idx >= 0 else None) if self.count >= self.window else None
        return self.best

    def _resync(self) -> None:
        rows = self._ring[: min(self.count, self.window)]
        with np.errstate(invalid="ignore"):
            fin = np.isfinite(rows)
            self._sum[:] = np.where(fin, rows, 0.0).sum(axis=0, dtype=np.float64)
        self._bad[:] = (~fin).sum(axis=0)

    def _select(self) -> int | None:
        e = self._sum
        if self._row_bad.any():
            e = np.where(self._bad > 0, np.inf, e)
        j = int(np.argmin(e))
        return j if math.isfinite(e[j]) else None

    def best_k(self, k: int) -> np.ndarray:
        """Indices of the ``k`` models with the smallest window error, best first (ties: lower index).

        Excluded models never appear, so fewer than ``k`` may come back; empty before ``W`` samples.
        With the C backend a compiled bounded-heap top-K (:func:`~llampc.adaptation.kernels.topk`),
        else :func:`~llampc.adaptation.kernels.topk_numpy`: the same indices in the same order.
        With the fused C window, the first call with a given ``k`` makes the following updates compute
        the top-``k`` inside their window pass (no second pass over ``N``); ``best_k(k)`` then returns
        that. Returns int64 ``(m,)``.
        """
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise LlampcInputError(f"best_k needs an integer k >= 1, got {k!r}")
        if self.count < self.window:
            return np.zeros(0, np.int64)
        if self._topk_cache is not None and k == self._k_hint:
            return self._topk_cache.copy()
        if self._fused is not None and k <= self.bank.n and k != self._k_hint:
            self._k_hint = int(k)
            self._topk_buf = np.empty(int(k), np.int64)
        if self._c_topk:
            return topk(self._sum, int(k), self._bad if self._row_bad.any() else None, self._threads)
        e = self.window_errors if self._row_bad.any() else self._sum  # no copy when nothing is excluded
        return topk_numpy(e, int(k))
