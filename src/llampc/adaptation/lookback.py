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

Preparation phase (feedback latency)
------------------------------------
The bank's prediction ``f_j(x_{k-1}, u_{k-1})`` does not need the new observation ``x_k``. As in
real-time iteration MPC, the work of a step splits into a *preparation* phase, done after ``u_{k-1}``
has been sent and while the plant moves, and a *feedback* phase from ``x_k`` to ``u_k``: with the C
kernel, :meth:`LookBack.prepare` ``(x_{k-1}, u_{k-1})`` computes and stores the RK4 increments of
every model (the caller's thread, the kernel's OpenMP threads), and :meth:`LookBack.update` with
bitwise the same ``x_prev`` and ``u_prev`` only compares them with ``x_k`` (errors, window
bookkeeping, argmin, top-K: one memory pass; on one thread below
:data:`~llampc.adaptation.kernels.COMPARE_PARALLEL_MIN_MODELS` models). Any other update (no prepare,
other inputs, a failed prediction, a rejected sample, a reset in between) takes the fused path. Both
paths give bit-identical results (the same float32 arithmetic). The computation per step is the same
plus one pass over the stored increments; the feedback latency shrinks (``llampc bench``). Memory:
the increments, ``6 N`` float32 (24 MB at ``N = 10^6``), allocated on the first ``prepare``. The
controller calls it from :meth:`~llampc.control.LLAController.prepare_next`; ``prepare_ahead="auto"``
(the default) prepares whenever the C kernel runs the whole bank. (Why synchronous, not on a
background thread: see benchmarks/README.md.)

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

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..errors import LlampcInputError
from ..settings import (
    check_value,
    in_range,
    integer,
    one_of,
    positive,
    setting,
    validate,
)
from .bank import ModelBank
from .kernels import BACKENDS, make_kernel, topk, topk_numpy
from .kernels.interface import PredictionKernel, WindowKernel, check_weights

DEFAULT_WINDOW = 10
"""Look-back window ``W`` [steps]: the paper's 0.2 s at Ts = 0.02 s."""

DEFAULT_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
"""Default weights of the squared error per state component ``[x, y, psi, vx, vy, omega]``: the
paper's plain ``||x_k - f(x_{k-1}, u_{k-1})||^2`` (SI units).

Chosen by ``benchmarks/study_lookback.py``: neither weighting the velocities and a scaled yaw rate
only nor the inverse variance of the one-step errors selected better beyond the seed-to-seed spread,
so the simplest one stays (figures: benchmarks/README.md). In SI units the yaw-rate error dominates, which makes
``[0, 0, 0, 1, 1, 1]`` give the same selections."""


DEFAULT_DROP_SAMPLES = 2
"""Short window of the friction-drop detector [samples] (see
:class:`~llampc.adaptation.friction.DropDetector` and benchmarks/README.md, "Sudden drop")."""

DEFAULT_DROP_THRESHOLD = 0.04
"""mu gap between the full and the short window's estimate that counts as a drop."""

DEFAULT_DROP_Z = 3.0
"""Gap in units of its running RMS that counts as a drop."""

DEFAULT_DROP_HOLD = 10
"""Steps a detection holds the conservative estimate (the full window ``W``: by then it holds only
samples after the drop)."""

DEFAULT_DROP_NOISE_SAMPLES = 5
"""Short window of the friction-drop detector's test under observation noise [samples] (see
:meth:`~llampc.adaptation.friction.DropDetector.update` and benchmarks/README.md, "a drop test under
observation noise")."""

DEFAULT_DROP_NOISE_K = 1.0
"""CUSUM allowance of the noise test [RMS of its gap]."""

DEFAULT_DROP_NOISE_H = 3.0
"""CUSUM level of the noise test at which a drop is detected [RMS of its gap]."""

DEFAULT_MU_GATE = (0.25, -0.1, 0.3)
"""Window gate of the family friction estimate (``mu_family``): ``(turn, brake, throttle)``: a sample counts
when the lateral acceleration ``|vx omega|`` at its start is above ``turn x mu g`` and every drive
command ``d`` of the window's samples is in ``(brake, throttle)`` (a part-throttle or coasting turn)."""

MODEL_MEANS = ("geometric", "arithmetic")
"""How :meth:`LookBack.mean_model` averages the best models' ``theta``."""

DEFAULT_MODEL_MEAN = "geometric"
"""The tyre parameters ``B, C, D`` of the best models are averaged in ``log`` (a geometric mean): only
products of them are identified (the cornering stiffness ``B C D``, the peak ``D``), the best models lie
along such a product, and the arithmetic mean of factors constrained by a product is biased high
(Jensen): at constant grip it put the MPC's ``D`` above the truth, and an optimistic ``D`` costs lap
time in the hairpins (figures: benchmarks/README.md, "Measurement notes moved from the code (look-back
model mean)")."""

MU_MEANS = MODEL_MEANS
"""How the friction estimate averages the ``K`` best models' friction (``[lookback] mu_mean``)."""

MODEL_FRICTIONS = ("window", "estimate")
"""Where the friction of LLA-MPC's MPC model comes from (``[lookback] model_friction``)."""

MU_CORRECTIONS = ("off", "peak", "peak-stiffness")
"""Local corrections of LLA-MPC's model and raw friction estimate (``[lookback] mu_correct``,
:class:`~llampc.adaptation.fit.PeakCorrection`)."""

PLAIN_ESTIMATE = {"mu_warmup": False, "mu_gamma": 0.0, "mu_gamma_drop": 0.0, "model_friction": "window",
                  "mu_correct": "off"}
"""``[lookback]`` keys of the friction estimate before 2026-12-17: the race's ``gamma`` from the first
sample and the window's own model for the MPC, uncorrected (today's defaults: the slow estimate, ``mu_gamma``,
``mu_warmup``, ``mu_gamma_drop``, the model on its friction, ``model_friction = "estimate"``, and the local
correction ``mu_correct = "peak-stiffness"``)."""

DEFAULT_MU_MEAN = "geometric"
"""The friction estimate's average of the best models: the peaks ``Df, Dr`` in log, as
:data:`DEFAULT_MODEL_MEAN` does, so the estimate is the friction of the MPC's model (see
:func:`~llampc.adaptation.friction.top_k_mu`); the plain mean of their ``mu`` (``"arithmetic"``, the
paper's eq. (9) with ``K`` models) reads high by half the top-K's relative variance (benchmarks/README.md,
"The friction estimate's bias at constant low grip")."""

_LOG_MEAN = np.array([True] * 6 + [False] * 2)
"""Columns of ``theta`` averaged in log by the geometric mean: ``Bf, Br, Cf, Cr, Df, Dr`` (> 0 in every
bank); the resistances ``Cr0, Cr2`` enter additively (and may be 0): arithmetic mean."""


def _mu_family(v):
    from ..vehicle import MODELS

    return None if v == "off" or v in MODELS else f"must be 'off' or a model structure ({', '.join(MODELS)})"


def _mu_gate(v):
    try:
        a = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        return "must be three numbers [turn, brake, throttle]"
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        return "must be three finite numbers [turn, brake, throttle]"
    return None if a[0] >= 0 and a[1] < a[2] else "needs turn >= 0 and brake < throttle"


def _boolean(v):
    return None if isinstance(v, (bool, np.bool_)) else "must be true or false"


def _bool_or_auto(v):
    return None if isinstance(v, (bool, np.bool_)) or v == "auto" else "must be true, false or 'auto'"


@dataclass(frozen=True)
class LookBackSettings:
    """The options of :class:`LookBack`; a race's ``[lookback]`` table sets all but ``window``, ``dt``
    and ``backend`` (its top-level ``window``, ``dt`` and ``bank_backend``)."""

    window: int = setting(DEFAULT_WINDOW, "look-back window W [steps]", check=integer(1))
    weights: tuple[float, ...] = setting(DEFAULT_WEIGHTS, "weights of the squared one-step error per state "
                                         "component [x, y, psi, vx, vy, omega]", check=check_weights)
    backend: str = setting("auto", "bank kernel backend (see llampc.adaptation.kernels)", check=one_of(*BACKENDS))
    dt: float = setting(0.02, "sampling period of the updates [s]", check=positive)
    substeps: int = setting(1, "RK4 sub-steps of the bank's one-step prediction (the MPC's prediction "
                               "model uses the same)", check=integer(1, 1000))
    threads: int = setting(2, "threads of the C kernel", check=integer(1, 1024))
    resync_every: int = setting(1000, "steps between exact recomputations of the window sum from the ring",
                                check=integer(1))
    prepare_ahead: bool | str = setting("auto", "predict the step just taken with every model in the "
                                        "controller's preparation phase, after the input is sent, so the next "
                                        "step only compares (same results; lower input latency): true, false, "
                                        "or 'auto' (with the C kernel)", check=_bool_or_auto)
    drop_samples: int = setting(DEFAULT_DROP_SAMPLES, "friction-drop detector (LLA-MPC): samples of the short "
                               "window compared with the full one (0: off; off too when not below window)",
                               check=integer(0))
    drop_threshold: float = setting(DEFAULT_DROP_THRESHOLD, "friction-drop detector: a drop is detected when "
                                    "the mean mu of the best models of the short window is this far below "
                                    "the full window's", check=in_range(0.0, 10.0, lo_open=True))
    drop_z: float = setting(DEFAULT_DROP_Z, "friction-drop detector: the gap must also exceed this many times "
                            "its running RMS (with observation noise the short window scatters)",
                            check=in_range(0.0, 100.0))
    drop_hold: int = setting(DEFAULT_DROP_HOLD, "friction-drop detector: steps after the last detection "
                             "during which the friction estimate cannot rise (the MPC keeps the full "
                             "window's models)", check=integer(1))
    drop_noise_samples: int = setting(DEFAULT_DROP_NOISE_SAMPLES, "friction-drop detector under observation noise "
                                      "(only once the noise-free test stands down): samples of its short window "
                                      "(0: off; off too when not below window)", check=integer(0))
    drop_noise_k: float = setting(DEFAULT_DROP_NOISE_K, "friction-drop detector under noise: allowance of the CUSUM "
                                  "of the gap in units of its running RMS (subtracted per step)",
                                  check=in_range(0.0, 100.0))
    drop_noise_h: float = setting(DEFAULT_DROP_NOISE_H, "friction-drop detector under noise: a drop is detected when "
                                  "the CUSUM exceeds this", check=in_range(0.0, 1000.0, lo_open=True))
    drop_release: int = setting(2, "friction-drop tests under noise (the noise test above, the [refine] fit's peak "
                                "test): release a detection's hold early once the test's short-window estimate is "
                                "back within its gap's RMS of the estimate before the "
                                "detection for this many samples in a row, and restore that estimate (a false "
                                "alarm then costs a few steps, not the hold; benchmarks/README.md, 'A drop test under noise whose false "
                                "alarms cost a few steps'); 0: off, the full hold",
                                check=integer(0, 1000))
    drop_residual_h: float = setting(4.0, "friction-drop detector under noise: a second test beside the CUSUM of "
                                     "the gap, a CUSUM of the selected model's one-step lateral residual (vy, omega) "
                                     "signed with the turn, in units of its RMS, on loaded samples only (a drop makes "
                                     "the car turn less than the model predicts once its tyres are loaded); a drop is "
                                     "detected when it exceeds this (0: off, the gap's CUSUM alone; benchmarks/README.md, "
                                     "'An earlier drop test with few false alarms under noise')", check=in_range(0.0, 1000.0))
    drop_residual_k: float = setting(0.5, "friction-drop detector under noise, residual test: CUSUM allowance [RMS] "
                                     "subtracted per step", check=in_range(0.0, 100.0))
    drop_residual_load: float = setting(0.3, "friction-drop detector under noise, residual test: a sample counts when "
                                        "its lateral acceleration |vx omega| is above this fraction of mu g (the "
                                        "estimate's)", check=in_range(0.0, 10.0))
    drop_residual_step: float = setting(0.1, "friction-drop detector under noise, residual test: a detection of it "
                                        "holds the friction estimate at most this much below the estimate before "
                                        "the detection (when the residual turns first the short window has not "
                                        "fallen yet, and its value, the hold of the gap's test, changes nothing); "
                                        "0: the short window's value only", check=in_range(0.0, 1.0))
    model_mean: str = setting(DEFAULT_MODEL_MEAN, "how the MPC's model averages the theta of the best models "
                              "(LLA-MPC model_top_k > 1): 'geometric' (the tyre factors B, C, D averaged in "
                              "log, the resistances Cr0, Cr2 plainly) or 'arithmetic' (every parameter plainly)",
                              check=one_of(*MODEL_MEANS))
    mu_mean: str = setting(DEFAULT_MU_MEAN, "how the friction estimate (and the drop detector) averages the K best "
                           "models (LLA-MPC mu_top_k > 1): 'geometric' (their Df, Dr averaged in log, as model_mean "
                           "does: the friction of the MPC's model) or 'arithmetic' (their mu = (Df + Dr) / (m g) "
                           "plainly, the paper's; the plain mean of peaks that only a product with B, C pins "
                           "down reads high)", check=one_of(*MU_MEANS))
    mu_family: str = setting("off", "friction estimate of LLA-MPC: 'off' (the bank's best models) or a model "
                             "structure whose one-parameter friction family (the nominal car, peaks Df, Dr x g) "
                             "is fitted to the gated samples (FamilyFrictionEstimator; the MPC gets the "
                             "family's model)", check=_mu_family)
    mu_memory: float = setting(10.0, "family friction estimate: time constant [s] of its forgetting error sum",
                               check=in_range(0.02, 1e4))
    mu_gate: tuple[float, ...] = setting(DEFAULT_MU_GATE, "family friction estimate: the samples it uses, "
                                         "[turn, brake, throttle]: |vx omega| above turn x mu g and the window's "
                                         "drive commands all in (brake, throttle)", check=_mu_gate)
    mu_warmup: bool = setting(True, "friction estimate of LLA-MPC: smooth with max(gamma, 1/n) on its n-th raw "
                              "estimate (the plain mean of the first ones) instead of gamma from the first on, so "
                              "that a slow gamma does not hold the initial mu0 for long", check=_boolean)
    mu_gamma: float = setting(0.1, "friction estimate of LLA-MPC from the bank's best models (not the fit's of "
                              "[refine]): its smoothing factor (0: the race's gamma, as the fit's)",
                              check=in_range(0.0, 1.0))
    mu_gamma_drop: float = setting(0.6, "friction estimate of LLA-MPC: its smoothing factor from a detection of the "
                                   "friction-drop detector to drop_hold + window steps after the last one (0: the "
                                   "race's gamma throughout): a slow gamma still follows a detected drop fast",
                                   check=in_range(0.0, 1.0))
    model_friction: str = setting("estimate", "the MPC's model of LLA-MPC: 'window' (the best models' mean theta as "
                                  "it is) or 'estimate' (its Df, Dr scaled so that its friction is the friction "
                                  "estimate the planner gets: smoothed, after the drop detector)",
                                  check=one_of(*MODEL_FRICTIONS))

    mu_correct: str = setting("peak-stiffness", "LLA-MPC without [refine]: each step, Gauss-Newton steps from the best models' "
                              "mean theta on a common log-factor of Df, Dr ('peak'; 'peak-stiffness': also of Bf, "
                              "Br) over the last samples; the corrected model's friction is the raw estimate that "
                              "is smoothed, the drop detector stays on the bank ('off': none)",
                              check=one_of(*MU_CORRECTIONS))
    mu_correct_samples: int = setting(0, "mu_correct: samples it fits (0: the window W)", check=integer(0, 100_000))
    mu_correct_iters: int = setting(1, "mu_correct: Gauss-Newton steps per step (each from the last one; a step that "
                                    "does not lower the error is not taken)", check=integer(1, 20))
    mu_correct_noisy: bool = setting(False, "mu_correct also in races with observation noise (the state estimator "
                                     "running; false: off there, where it raised the friction error)", check=_boolean)
    mu_correct_jit: bool = setting(True, "mu_correct: compile its Gauss-Newton function to C (CasADi codegen + the "
                                   "system C compiler, cached like the NMPC's QP builder) on the JIT thread and swap "
                                   "it in when done, if it gives the interpreted function's outputs bitwise (about 5 "
                                   "x faster; false: interpreted)", check=_boolean)

    def __post_init__(self):
        if check_weights(self.weights) is None:  # TOML gives a list, callers an array: store floats
            object.__setattr__(self, "weights", tuple(float(w) for w in np.asarray(self.weights, np.float64)))
        if _mu_gate(self.mu_gate) is None:
            object.__setattr__(self, "mu_gate", tuple(float(w) for w in np.asarray(self.mu_gate, np.float64)))
        validate(self)


_DEFAULTS = LookBackSettings()
_OPTION_NAMES = frozenset(f.name for f in dataclasses.fields(LookBackSettings)) - {"window", "weights", "backend"}
"""The keyword options of :class:`LookBack` besides ``window``, ``weights`` and ``backend``."""


class LookBack:
    """Sliding-window selection of the best model of a bank.

    Parameters
    ----------
    bank : the :class:`~llampc.adaptation.ModelBank`.
    window, weights, backend, **options : the fields of :class:`LookBackSettings` by name (the defaults are
        its defaults; an unknown name raises :class:`~llampc.errors.LlampcInputError`); :attr:`settings`
        holds them.
        ``backend`` names the kernel (:mod:`llampc.adaptation.kernels`), :attr:`backend_name` says
        which one runs. ``prepare_ahead`` says whether a controller should call :meth:`prepare` in its
        preparation phase (read by :class:`~llampc.control.LLAController`): True, False (the fused path
        only) or ``"auto"``: True when :attr:`can_prepare`; the resolved value is :attr:`prepare_ahead`.
        :meth:`prepare` itself works either way. The ``drop_*`` settings are read by the controller's
        :class:`~llampc.adaptation.friction.DropDetector` (the look-back itself gives
        :meth:`recent_best_k`, whatever they are). ``model_mean`` is the average of :meth:`mean_model`,
        ``mu_mean`` the one of the friction estimate and the drop detector (read by them).
        ``mu_warmup``, ``mu_gamma``, ``mu_gamma_drop``, ``model_friction`` and ``mu_correct*`` are read by
        the controller and its factory. The other
        ``mu_*`` settings are read by the controller's factory
        (:class:`~llampc.adaptation.friction.FamilyFrictionEstimator`; :attr:`last_sample`).
    """

    def __init__(self, bank: ModelBank, window: int = _DEFAULTS.window, weights=_DEFAULTS.weights,
                 backend: str = _DEFAULTS.backend, **options):
        if not isinstance(bank, ModelBank):
            raise LlampcInputError(f"LookBack needs a ModelBank, got {type(bank).__name__}")
        unknown = sorted(set(options) - _OPTION_NAMES)
        if unknown:
            raise LlampcInputError(f"LookBack: unknown option(s) {', '.join(map(repr, unknown))}; known: "
                                   f"{', '.join(sorted(_OPTION_NAMES))}")
        s = LookBackSettings(window=window, weights=weights, backend=backend, **options)
        self.settings = s
        """The validated options (:class:`LookBackSettings`)."""
        self.bank = bank
        self.window = int(s.window)
        self.dt = float(s.dt)
        self.resync_every = int(s.resync_every)
        self.kernel = make_kernel(bank, s.weights, s.backend, s.substeps, s.threads)
        self.weights = self.kernel.weights
        n = bank.n
        self._ring = np.zeros((self.window, n), self.kernel.dtype)
        self._row_bad = np.zeros(self.window, bool)
        self._sum = np.zeros(n, np.float64)
        self._bad = np.zeros(n, np.int32)
        # the optional capabilities of kernels.interface, used when one kernel runs the whole bank
        parts = self.kernel.parts
        part = parts[0][1] if len(parts) == 1 else None
        self._fused = part if isinstance(part, WindowKernel) and part.fused_window else None
        self._predictor = self._fused if isinstance(self._fused, PredictionKernel) else None
        # best_k in C (bounded heaps, exact same result as the numpy path) with the C backend
        self._c_topk = self.kernel.backend == "c"
        self.prepare_ahead = bool(self.can_prepare if s.prepare_ahead == "auto" else s.prepare_ahead)
        """Whether the controller prepares the next step's prediction (see ``prepare_ahead`` above)."""
        # best_k fused into the window pass: after a first best_k(k), each fused update also computes the
        # top-k of the new sums (exact, the same as topk) and best_k(k) of that step returns it
        self._k_hint: int | None = None
        self._topk_buf: np.ndarray | None = None
        # the same for recent_best_k(k, m), the drop detector's short window (the last m rows' sums)
        self._recent_hint: tuple[int, int] | None = None
        self._recent_buf: np.ndarray | None = None
        # preparation phase: the increments (allocated on the first prepare) and the inputs they are for
        self._pred: np.ndarray | None = None
        self._prep_key: tuple | None = None
        self.reset()

    @classmethod
    def from_settings(cls, bank: ModelBank, settings: LookBackSettings) -> "LookBack":
        """A look-back over ``bank`` with ``settings``."""
        return cls(bank, **{f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)})

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget all samples (the window starts empty) and a prepared prediction."""
        self._prep_key = None
        self._pred_used = False  # whether the last update compared a prepared prediction (self._pred)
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
        self.last_sample: tuple | None = None
        """The last accepted sample ``(x_prev, u_prev, x_obs)`` (float64 arrays; None before one or
        after a rejected one)."""
        self.best: int | None = None
        """Index of the selected model (``None`` before ``W`` samples or when all are excluded)."""
        self._topk_cache: np.ndarray | None = None  # the fused top-k of the current sums (or None)
        self._recent_cache: np.ndarray | None = None  # the fused recent top-k of the last rows (or None)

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

    @property
    def newest_errors(self) -> np.ndarray:
        """The errors of the last accepted sample, ``(N,)`` in the kernel's dtype (``+inf`` for
        non-finite ones; a view of the ring: copy it to keep it)."""
        return self._ring[(self._pos - 1) % self.window]

    def replace_models(self, rows, theta, parents) -> None:
        """Bank refinement: models ``rows (m,)`` get the parameters ``theta (m, 8)`` (bank and kernel)
        and *inherit the window of* ``parents (m,)``: their ring entries, sums and exclusion counts
        (the bookkeeping stays exact; the inherited errors stand for the new models' own until they
        have left the window). Drops a prepared prediction and the fused top-K; :attr:`best` is
        recomputed."""
        rows = np.asarray(rows, np.int64)
        parents = np.asarray(parents, np.int64)
        if rows.shape != parents.shape:
            raise LlampcInputError("LookBack.replace_models: rows and parents must have the same shape")
        self.bank.replace_rows(rows, theta)
        self._pred_used = False  # the stored prediction is of the old models
        self.kernel.set_rows(rows, self.bank.theta[rows])
        if self._fused is not None and not self._fused.fused_window:
            raise LlampcInputError("LookBack.replace_models: a parameter overflows the kernel's float32")
        cols = self._ring[:, parents]
        self._ring[:, rows] = cols
        self._sum[rows] = self._sum[parents]
        self._bad[rows] = self._bad[parents]
        if self._bad[rows].any():
            self._row_bad |= ~np.isfinite(cols).all(axis=1)
        self._prep_key = None
        self._topk_cache = None
        self._recent_cache = None
        if self.count >= self.window:
            self.best = self._select()

    # -- preparation phase ---------------------------------------------------------------------
    @property
    def can_prepare(self) -> bool:
        """Whether :meth:`prepare` computes a prediction (one kernel runs the whole bank and it is a
        :class:`~llampc.adaptation.kernels.interface.PredictionKernel`, as the C kernel is)."""
        return self._predictor is not None

    def prepare(self, x_prev, u_prev) -> bool:
        """Preparation phase: compute the bank's prediction from ``x_prev (6,)`` with ``u_prev (2,)`` now,
        for the next :meth:`update`, which uses it when its ``x_prev`` and ``u_prev`` are bitwise these
        (see the module docstring). Returns whether a prediction was made (False without
        :attr:`can_prepare` or for non-finite inputs: nothing to prepare); an unused earlier one is dropped."""
        self._prep_key = None
        self._pred_used = False  # the stored prediction is about to be another sample's
        if not self.can_prepare:
            return False
        x_prev = np.array(x_prev, np.float64)
        u_prev = np.array(u_prev, np.float64)
        if x_prev.shape != (6,) or u_prev.shape != (2,):
            raise LlampcInputError(f"LookBack.prepare needs x_prev (6,), u_prev (2,); got "
                                   f"{x_prev.shape}, {u_prev.shape}")
        if not (np.all(np.isfinite(x_prev)) and np.all(np.isfinite(u_prev))):
            return False
        if self._pred is None:
            self._pred = self._predictor.prediction_buffer()
        self._predictor.predict(x_prev, u_prev, self.dt, self._pred)  # raises: nothing is marked prepared
        self._prep_key = (x_prev.tobytes(), u_prev.tobytes())
        return True

    def _take_prepared(self, x_prev: np.ndarray, u_prev: np.ndarray) -> bool:
        """Consume the prepared prediction; whether it is one of these inputs."""
        key, self._prep_key = self._prep_key, None
        return key is not None and key == (x_prev.tobytes(), u_prev.tobytes())

    # -- update --------------------------------------------------------------------------------
    def update(self, x_prev, u_prev, x_obs) -> int | None:
        """Add the sample ``(x_prev, u_prev) -> x_obs`` and return the selected model index or None."""
        x_prev = np.asarray(x_prev, np.float64)
        u_prev = np.asarray(u_prev, np.float64)
        x_obs = np.asarray(x_obs, np.float64)
        if x_prev.shape != (6,) or u_prev.shape != (2,) or x_obs.shape != (6,):
            raise LlampcInputError(f"LookBack.update needs x_prev (6,), u_prev (2,), x_obs (6,); got "
                                   f"{x_prev.shape}, {u_prev.shape}, {x_obs.shape}")
        prepared = self._take_prepared(x_prev, u_prev) if self._prep_key is not None else False
        # a prepared x_prev, u_prev are finite (prepare made nothing for other ones)
        if not ((prepared or (np.isfinite(x_prev).all() and np.isfinite(u_prev).all()))
                and np.isfinite(x_obs).all()):
            self.last_rejected = True
            self.last_sample = None
            self.n_rejected += 1
            return self.best
        self.last_rejected = False
        self.last_sample = (x_prev, u_prev, x_obs)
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

    def _recent_arg(self, slot: int) -> tuple | None:
        """The kernel's ``recent`` argument for the update into ring row ``slot`` (see
        :meth:`recent_best_k`), or None: no hint, or fewer than its ``m`` rows after the update."""
        if self._recent_hint is None:
            return None
        m = self._recent_hint[1]
        if m > self.window or self.count + 1 < m:
            return None
        return self._ring, tuple((slot - i) % self.window for i in range(1, m)), self._recent_buf

    def _update_fused(self, x_prev, u_prev, x_obs, slot, row, prepared=False) -> int | None:
        self._topk_cache = None
        self._recent_cache = None
        ready_after = self.count + 1 >= self.window
        tk = self._topk_buf if self._k_hint is not None and ready_after else None
        rc = self._recent_arg(slot)
        self._pred_used = prepared  # (:meth:`residual` reads that prediction until the next update)
        if prepared:  # the errors from the prediction prepare() stored (bit-identical to window_step)
            self.n_prepared += 1
            r = self._predictor.window_from_prediction(self._pred, x_prev, x_obs, row, self._sum, self._bad,
                                                   self.count >= self.window, tk, rc)
        else:
            r = self._fused.window_step(x_prev, u_prev, x_obs, self.dt, row, self._sum, self._bad,
                                        self.count >= self.window, tk, rc)
        idx, nbad, cache = r[0], r[1], None
        if tk is not None:
            cache = tk[:r[2]].copy()
        if rc is not None:
            self._recent_cache = self._recent_buf[:r[3]].copy()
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
        check_value("LookBack.best_k: k", k, integer(1))
        if self.count < self.window:
            return np.zeros(0, np.int64)
        if self._topk_cache is not None and k == self._k_hint:
            return self._topk_cache.copy()
        if self._fused is not None and k <= self.bank.n and k != self._k_hint:
            self._k_hint = int(k)
            self._topk_buf = np.empty(int(k), np.int64)
        if self._c_topk:
            return topk(self._sum, int(k), self._bad if self._row_bad.any() else None, self.settings.threads)
        e = self.window_errors if self._row_bad.any() else self._sum  # no copy when nothing is excluded
        return topk_numpy(e, int(k))

    def mean_model(self, k: int) -> np.ndarray | None:
        """The mean ``theta (8,)`` of the ``k`` best models of the window (:meth:`best_k`), averaged as
        ``settings.model_mean`` says (see :data:`DEFAULT_MODEL_MEAN`); None before ``W`` samples or when
        every model is excluded. ``k = 1``: the best model's own ``theta``, whatever the average."""
        check_value("LookBack.mean_model: k", k, integer(1))
        idx = self.best_k(k)
        if idx.size == 0:
            return None
        theta = self.bank.theta[idx]
        if idx.size == 1:
            return theta[0].copy()
        if self.settings.model_mean == "arithmetic":
            return theta.mean(axis=0)
        out = theta.mean(axis=0)
        out[_LOG_MEAN] = np.exp(np.log(theta[:, _LOG_MEAN]).mean(axis=0))
        return out

    def residual(self, j: int) -> np.ndarray | None:
        """The newest sample's one-step residual ``x_obs - f_j(x_prev, u_prev)`` of model ``j`` (float64
        ``(6,)``, the heading's wrapped), or None without an accepted last sample. For a test on the signs
        of the errors, which the window's squared errors do not keep. When that update used a prepared
        prediction (:meth:`prepare`), its stored float32 increment (no integration); else the bank's
        integration (``rk4``, ``substeps``) in float64 numpy."""
        if self.last_sample is None:
            return None
        x_prev, u_prev, x_obs = self.last_sample
        j = int(j)
        if self._pred_used and self._pred is not None:
            r = x_obs - x_prev - self._pred[j // 1024, :, j % 1024]  # the C layout (prediction_buffer)
        else:
            from ..vehicle import MODELS, rk4

            f = MODELS[self.bank.structure_name(j)].numpy
            r = x_obs - rk4(f, x_prev, u_prev, self.bank.theta[j], self.bank.consts, self.dt, self.settings.substeps)
        r[2] = math.remainder(float(r[2]), 2.0 * math.pi)
        return r

    def recent_errors(self, m: int) -> np.ndarray:
        """Sum of the errors of the last ``min(m, W, count)`` accepted samples per model, ``(N,)`` float64
        (``+inf`` for a model with a non-finite error among them); zeros before the first sample.
        Costs ``O(m N)``: the short window of :class:`~llampc.adaptation.friction.DropDetector`."""
        check_value("LookBack.recent_errors: m", m, integer(1))
        m = min(int(m), self.window, self.count)
        rows = [(self._pos - 1 - i) % self.window for i in range(m)]
        if m < 2:  # (float64 sums in the same order as a zero-started loop: bit for bit the same)
            return self._ring[rows[0]].astype(np.float64) if m else np.zeros(self.bank.n, np.float64)
        out = np.add(self._ring[rows[0]], self._ring[rows[1]], dtype=np.float64)  # one pass, no zeroed buffer
        for r in rows[2:]:
            out += self._ring[r]
        return out

    def recent_best_k(self, k: int, m: int) -> np.ndarray:
        """Like :meth:`best_k`, over the last ``m`` accepted samples only (:meth:`recent_errors`):
        indices of the ``k`` best models, best first, int64; empty before the first sample.

        With the fused C window, the first call (``2 <= m <= 65``) makes the following updates compute
        the top-``k`` of its ``(k, m)`` inside their window pass (the same indices: the same float64
        sums, an exact top-K); ``recent_best_k`` with that ``(k, m)`` then returns it (other ones are
        computed as before)."""
        check_value("LookBack.recent_best_k: k", k, integer(1))
        check_value("LookBack.recent_best_k: m", m, integer(1))
        if self._recent_cache is not None and (int(k), int(m)) == self._recent_hint:
            return self._recent_cache.copy()
        if self._fused is not None and self._recent_hint is None and k <= self.bank.n and 2 <= m <= 65:
            self._recent_hint = (int(k), int(m))
            self._recent_buf = np.empty(int(k), np.int64)
        e = self.recent_errors(m)
        if self.count == 0:
            return np.zeros(0, np.int64)
        if self._c_topk:
            return topk(e, int(k), None, self.settings.threads)
        return topk_numpy(e, int(k))
