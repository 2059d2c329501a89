"""Friction estimate from the selected model(s) (paper, Sec. III-C, eqs. (9)-(10)).

``mu_bar_k = (Df + Dr) / (m g)`` of the selected model (or the mean over the ``K`` best), smoothed
``mu_k = gamma mu_bar_k + (1 - gamma) mu_{k-1}``; ``mu_k = mu0`` until a first model is selected.
(The paper prints ``2 m g``; see :mod:`llampc.vehicle.params` for why the sum of the per-axle peak
forces is divided by ``m g``.)
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import LlampcInputError
from ..settings import check_value, in_range, integer, one_of
from ..vehicle import friction_coefficient
from ..vehicle.params import G
from .lookback import DEFAULT_MU_MEAN, MU_MEANS

DEFAULT_GAMMA = 0.3
"""Smoothing factor chosen by ``benchmarks/study_lookback.py`` (a time constant of about 3 steps):
smaller errors than no smoothing, a faster response than gamma = 0.1 (figures: benchmarks/README.md).
``K = 1`` stays the estimator's default as in the paper; averaging the ``K`` best models reduces the
error further."""


def top_k_mu(bank, idx: np.ndarray, mean: str = "arithmetic") -> float:
    """The friction of the models ``idx`` of ``bank`` (``idx.size >= 1``): the mean of their ``mu``
    (``"arithmetic"``), or ``(Df + Dr) / (m g)`` of their peaks averaged in log (``"geometric"``).

    Why the geometric mean: a window mostly pins down products of the tyre factors (the cornering
    stiffness ``B C D``), so the best models spread along such a product, evenly in ``log D``; their
    plain mean of ``D`` is then high by about half the spread's relative variance (Jensen), more the
    larger ``K`` and the less informative the window (benchmarks/README.md, "The friction estimate's
    bias at constant low grip"). It is also the friction of the MPC's model (``model_mean``)."""
    if mean == "arithmetic":
        mu = bank.mu.take(idx)
        return float(np.add.reduce(mu) / mu.size)  # np.mean's arithmetic: pairwise sum, one division
    peaks = np.exp(np.log(bank.theta[idx][:, 4:6]).mean(axis=0))
    return float(friction_coefficient(peaks[0], peaks[1], bank.consts[2]))


class FrictionEstimator:
    """Exponentially smoothed friction coefficient of the selected model(s).

    Parameters
    ----------
    gamma : smoothing factor in ``(0, 1]`` (1: no smoothing).
    mu0 : estimate before the first selection (the paper starts at 1.0).
    K : number of best models averaged for ``mu_bar`` (used by :meth:`update_from`).
    mean : how they are averaged (:func:`top_k_mu`): ``"arithmetic"``, ``"geometric"``, or None (the
        default): the look-back's ``settings.mu_mean``.
    warmup : smooth the ``n``-th raw estimate with ``max(gamma, 1 / n)`` (the plain mean of the first
        ones, then the exponential smoothing), so that a slow ``gamma`` does not hold ``mu0`` for long
        (``[lookback] mu_warmup``); False: ``gamma`` from the first one on (the paper's).
    """

    def __init__(self, gamma: float = DEFAULT_GAMMA, mu0: float = 1.0, K: int = 1, mean: str | None = None,
                 warmup: bool = False):
        if not (isinstance(gamma, (int, float)) and 0.0 < gamma <= 1.0):
            raise LlampcInputError(f"FrictionEstimator gamma must be in (0, 1], got {gamma!r}")
        if not (isinstance(mu0, (int, float)) and math.isfinite(mu0) and mu0 > 0):
            raise LlampcInputError(f"FrictionEstimator mu0 must be finite and > 0, got {mu0!r}")
        check_value("FrictionEstimator K", K, integer(1))
        if mean is not None:
            check_value("FrictionEstimator mean", mean, one_of(*MU_MEANS))
        if not isinstance(warmup, (bool, np.bool_)):
            raise LlampcInputError(f"FrictionEstimator warmup must be true or false, got {warmup!r}")
        self.mean = mean
        self.warmup = bool(warmup)
        self.gamma = float(gamma)
        self.mu0 = float(mu0)
        self.K = int(K)
        self.reset()

    def reset(self) -> None:
        """Back to ``mu0`` (no selection seen)."""
        self.mu = self.mu0
        """The current estimate ``mu_k``."""
        self.mu_bar: float | None = None
        """The last raw estimate ``mu_bar_k`` (None before the first selection)."""
        self.mu_bar_bank: float | None = None
        """The last raw estimate before a correction's ``scale`` (:meth:`update_from`; else ``mu_bar``):
        the drop detector's reference."""
        self.mu_std = float("nan")
        """Standard deviation of ``mu`` over the ``K`` best models at the last :meth:`update_from` (0 for
        ``K = 1``; NaN before the first selection)."""
        self.n_updates = 0
        """Raw estimates smoothed in since the last reset."""

    def update(self, mu_bar: float | None, gamma: float | None = None) -> float:
        """One smoothing step with the raw estimate ``mu_bar`` (None, NaN: no selection, keep ``mu``);
        ``gamma``: this step's smoothing factor instead of :attr:`gamma` (None: :attr:`gamma`)."""
        if mu_bar is None or not math.isfinite(mu_bar):
            return self.mu
        self.mu_bar = self.mu_bar_bank = float(mu_bar)
        self.n_updates += 1
        g = self.gamma if gamma is None else float(gamma)
        g = max(g, 1.0 / self.n_updates) if self.warmup else g
        self.mu = g * self.mu_bar + (1.0 - g) * self.mu
        return self.mu

    def update_from(self, lookback, gamma: float | None = None, scale: float | None = None) -> float:
        """One step from a :class:`~llampc.adaptation.LookBack`: the friction of its ``K`` best models
        (:func:`top_k_mu`; ``mu_std``: the spread of their ``mu`` about its plain mean), times ``scale``
        when given (a local correction, ``[lookback] mu_correct``; :attr:`mu_bar_bank` keeps the
        uncorrected one), smoothed with ``gamma`` (None: :attr:`gamma`)."""
        raw = self._raw_from(lookback)
        if raw is None or scale is None:
            return self.update(raw, gamma)
        mu = self.update(raw * scale, gamma)
        self.mu_bar_bank = raw
        return mu

    def _raw_from(self, lookback) -> float | None:
        """The raw estimate of the look-back's ``K`` best models (None: none selected); sets :attr:`mu_std`."""
        self.mu_std = float("nan")
        if not lookback.ready:
            return None
        if self.K == 1:  # the mean of one value is that value
            best = lookback.best
            self.mu_std = float("nan") if best is None else 0.0
            return None if best is None else float(lookback.bank.mu[best])
        idx = lookback.best_k(self.K)
        if idx.size == 0:
            return None
        mu = lookback.bank.mu.take(idx)
        mean = float(np.add.reduce(mu) / mu.size)  # np.mean's arithmetic: pairwise sum, one division
        self.mu_std = float(np.sqrt(np.add.reduce((mu - mean) ** 2) / mu.size))
        how = self.mean if self.mean is not None else getattr(lookback.settings, "mu_mean", DEFAULT_MU_MEAN)
        return mean if how == "arithmetic" else top_k_mu(lookback.bank, idx, how)


class _HeldDetection:
    """What a drop test does on a detection: hold the estimate at the lowest conservative value seen,
    for ``hold`` steps after the last detection (the fields ``hold``, ``detections``, ``active``,
    ``_left``, ``_mu_hold``, ``since_detection`` and ``_counted`` are the test's), or until an early
    release (:meth:`_release_check`; fields ``release``, ``releases``, ``_mu_ref``, ``_back``)."""

    def _reset_release(self) -> None:
        self.releases = 0
        """Holds released early (``release``) since the last reset."""
        self._mu_ref = float("nan")  # the estimate before the held detection (NaN: no release)
        self._back = 0  # samples in a row with the test's short-window estimate back at that estimate

    def _detect_released(self, mu_hold: float, estimator: FrictionEstimator) -> None:
        """A detection that an early release may end: a new one notes the estimate it replaces."""
        if self._left == 0:
            self._mu_ref, self._back = estimator.mu, 0
        self._detect(mu_hold)

    def _release_check(self, estimator: FrictionEstimator, mu_short: float, rms: float) -> None:
        """A step without a detection: while a detection is held, end the hold when the test's
        short-window estimate ``mu_short`` has been back within ``rms`` of the estimate before the
        detection for ``release`` samples in a row, and restore that estimate (a drop keeps the short
        window low; the scatter behind a false alarm comes back within a few samples)."""
        if not (self.release and self._left > 0 and math.isfinite(self._mu_ref)):
            return
        self._back = self._back + 1 if mu_short >= self._mu_ref - rms else 0
        if self._back < self.release:
            return
        estimator.mu = max(estimator.mu, self._mu_ref)
        self._left, self._mu_hold, self._mu_ref = 0, math.inf, float("nan")
        self.since_detection = math.inf  # undone: not a drop (the controller's after-drop smoothing stops)
        self.releases += 1

    def _detect(self, mu_hold: float) -> None:
        """A detection with the conservative estimate ``mu_hold``."""
        if self._left == 0:
            self._mu_hold = math.inf
        self._left = self.hold
        self.detections += 1
        self._mu_hold = min(self._mu_hold, mu_hold)

    def _held(self, estimator: FrictionEstimator) -> float:
        """While a detection is held, ``estimator.mu`` at the held estimate; returns ``estimator.mu``."""
        if self.detections != self._counted:
            self._counted, self.since_detection = self.detections, 0
        else:
            self.since_detection += 1
        self.active = self._left > 0
        if self.active:
            self._left -= 1
            self._mu_hold = min(self._mu_hold, estimator.mu)
            estimator.mu = self._mu_hold
        return estimator.mu


class DropDetector(_HeldDetection):
    """Detector of a sudden friction drop in the look-back, and the conservative estimate after one.

    The full window (``W`` samples) follows a drop only once about half of it holds samples after the
    drop; a short window of the last ``m`` samples follows within a step or two, but scatters more.
    A drop is *detected* when the mean mu of the ``K`` best models of the short window is below the
    full window's (``estimator.mu_bar_bank``, before a local correction) by more than the bar ``max(threshold, z * rms)``; ``rms`` is
    the running root mean square of that gap (time constant ``1 / RMS_RATE`` steps; each gap clipped
    to its step's bar, so that a drop barely raises it). With observation noise the short window
    scatters, the gaps reach the bar often and the bar rises with them.

    At a detection the estimate drops at once (not smoothed) by the gap, less by as much as noise
    raised the bar; for ``hold`` steps after the last detection it cannot rise again. Only the
    friction estimate (hence the planner's speeds) changes; the MPC keeps the full window's model.
    The detector acts only after :data:`WARMUP` gaps (its bar has settled) and while the bar is at
    most :data:`NOISE_LIMIT` times its floor: with observation noise the bar rises well above its
    floor, the short window cannot tell a drop from its scatter, and acting on it cost lap time
    without fewer spins, so there the noise-free test stands down. In a race with observation noise
    (:meth:`expect_noise`), once it has (:attr:`noisy`, latched), the *noise test* runs instead when
    ``noise_window > 0`` (:meth:`_noise_test`: a CUSUM of the gap to a longer short window,
    :class:`NoiseCusum`). Noise-free races never run it, and without a detection nothing changes. Figures: benchmarks/README.md, "Sudden drop at the limit"
    and "A drop test under observation noise".

    Parameters
    ----------
    window : ``m``, samples of the short window (0 or >= the look-back's ``W``: off).
    threshold : the floor of the bar (the smallest gap that counts as a drop).
    z : the gap must also exceed ``z`` times its running RMS.
    hold : steps of the conservative estimate after the last detection.
    K : best models averaged for the short window's mu (the estimator's ``K``).
    noise_window, noise_k, noise_h : the noise test's short window (0 or >= ``W``: off), CUSUM
        allowance and level (:class:`NoiseCusum`).
    release : the noise test's early release (0: off): a detection's hold ends once the test's short
        window is back within its gap's RMS of the estimate before the detection for ``release``
        samples in a row, and that estimate is restored (``_release_check``).
    mean : how the short windows' best models are averaged (:func:`top_k_mu`; the estimator's:
        :meth:`from_lookback` passes the look-back's ``mu_mean``, the plain mean is only this default).
    residual_h, residual_k, residual_load : the noise test's second test, :class:`ResidualCusum` (level, 0:
        off; allowance; least load): a detection of either test is the noise test's.
    residual_step : a detection of the residual test holds at most the estimate before the detection less
        this (the short window may not have fallen yet); 0: as the gap's, the short window's value.
    """

    RMS_RATE = 0.02
    """Weight of a new squared gap in the running mean square (a time constant of 50 steps)."""

    WARMUP = 50
    """Gaps seen before the first detection (the bar's time constant: it has settled by then)."""

    NOISE_LIMIT = 2.0
    """The detector acts only while its bar is at most this many times its floor."""

    def __init__(self, window: int, threshold: float, hold: int, K: int = 1, z: float = 3.0,
                 noise_window: int = 0, noise_k: float = 1.0, noise_h: float = 3.0, mean: str = "arithmetic",
                 release: int = 0, residual_h: float = 0.0, residual_k: float = 0.5, residual_load: float = 0.3,
                 residual_step: float = 0.0):
        check_value("DropDetector window", window, integer(0))
        check_value("DropDetector release", release, integer(0))
        self.release = int(release)
        check_value("DropDetector mean", mean, one_of(*MU_MEANS))
        self.mean = mean
        check_value("DropDetector hold", hold, integer(1))
        check_value("DropDetector K", K, integer(1))
        check_value("DropDetector noise_window", noise_window, integer(0))
        for name, v, least in (("threshold", threshold, "> 0"), ("z", z, ">= 0"), ("noise_k", noise_k, ">= 0"),
                               ("noise_h", noise_h, "> 0"), ("residual_h", residual_h, ">= 0"),
                               ("residual_k", residual_k, ">= 0"), ("residual_load", residual_load, ">= 0"),
                               ("residual_step", residual_step, ">= 0")):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not (ok and (v > 0 or (v == 0 and least == ">= 0"))):
                raise LlampcInputError(f"DropDetector {name} must be finite and {least}, got {v!r}")
        self.window, self.threshold, self.hold = int(window), float(threshold), int(hold)
        self.K, self.z = int(K), float(z)
        self.noise_window, self.noise_k, self.noise_h = int(noise_window), float(noise_k), float(noise_h)
        self.residual = ResidualCusum(residual_k, residual_h, residual_load) if residual_h else None
        """The noise test's residual test (:class:`ResidualCusum`; None: off, ``residual_h`` 0)."""
        self.residual_step = float(residual_step)
        self.noise_expected = False
        """Whether the observations are noisy (:meth:`expect_noise`): only then may the noise test run."""
        self.reset()

    def expect_noise(self) -> None:
        """The race observes the state through noise (its state estimator runs): the noise test may
        run (when ``noise_window > 0``). Not for noise-free races: their bar too can rise above its
        noise limit (a small bank: 0.14 on the default constant race at N = 5000)."""
        self.noise_expected = self.noise_window > 0

    @classmethod
    def from_lookback(cls, lookback, K: int = 1) -> "DropDetector | None":
        """The detector of ``lookback.settings`` (``drop_samples``, ``drop_threshold``, ``drop_z``,
        ``drop_hold``, ``mu_mean``), or None when it is off there (``drop_samples`` 0 or not below the window)."""
        s = lookback.settings
        m = int(getattr(s, "drop_samples", 0))
        if m <= 0 or m >= lookback.window:
            return None
        mn = int(getattr(s, "drop_noise_samples", 0))
        return cls(m, s.drop_threshold, s.drop_hold, K, s.drop_z, mn if mn < lookback.window else 0,
                   getattr(s, "drop_noise_k", 1.0), getattr(s, "drop_noise_h", 3.0),
                   getattr(s, "mu_mean", DEFAULT_MU_MEAN), int(getattr(s, "drop_release", 0)),
                   getattr(s, "drop_residual_h", 0.0), getattr(s, "drop_residual_k", 0.5),
                   getattr(s, "drop_residual_load", 0.3), getattr(s, "drop_residual_step", 0.0))

    def reset(self) -> None:
        """No detection seen."""
        self.active = False
        """Whether a detection is being held (the estimate is conservative)."""
        self.detections = 0
        """Steps with a detection since the last reset."""
        self.mu_recent = float("nan")
        """The short window's mean mu of the last :meth:`update` (NaN when not computed)."""
        self._left = 0
        self._mu_hold = math.inf
        self.since_detection = math.inf
        """Updates since the last one with a detection (inf: none since the reset)."""
        self._counted = 0
        self._ms: float | None = None  # running mean square of the gap
        self._seen = 0  # gaps seen
        self.noisy = False
        """Whether the noise test runs (after :meth:`expect_noise`, latched once the bar has risen above
        its noise limit)."""
        self.mu_noise = float("nan")
        """The noise test's short window's mean mu of the last :meth:`update` (NaN when not computed)."""
        self._cusum = NoiseCusum(self.noise_k, self.noise_h)
        if self.residual is not None:
            self.residual.reset()
        self._reset_release()

    @property
    def gap_threshold(self) -> float:
        """The gap that counts as a drop now: ``max(threshold, z * rms)``."""
        return max(self.threshold, self.z * math.sqrt(self._ms)) if self._ms is not None else self.threshold

    def update(self, lookback, estimator: FrictionEstimator) -> float:
        """One step after ``estimator.update_from(lookback)``: detect, and while a detection is held
        keep ``estimator.mu`` at the conservative estimate. Returns ``estimator.mu``."""
        self.mu_recent = float("nan")
        if self.window <= 0 or self.window >= lookback.window or not lookback.ready or estimator.mu_bar is None:
            self.active = False
            return estimator.mu
        idx = lookback.recent_best_k(self.K, self.window)
        if idx.size:
            self.mu_recent = top_k_mu(lookback.bank, idx, self.mean)
            mu_bank = getattr(estimator, "mu_bar_bank", estimator.mu_bar)  # not a local correction's
            gap = mu_bank - self.mu_recent
            bar = self.gap_threshold
            self._seen += 1
            # acts only once the bar has settled, and while it is near its floor (see the class docstring)
            if gap > bar and self._seen > self.WARMUP and bar <= self.NOISE_LIMIT * self.threshold:
                self._mu_ref = float("nan")  # not the noise test's: no early release
                taken = gap - (bar - self.threshold)  # the gap, less the noise's share of the bar
                self._detect(mu_bank - taken)
            g2 = min(gap * gap, bar * bar)  # winsorised: a drop's gaps barely raise the bar
            self._ms = g2 if self._ms is None else self._ms + self.RMS_RATE * (g2 - self._ms)
            if self.noise_expected and not self.noisy:
                self.noisy = self._seen > self.WARMUP and bar > self.NOISE_LIMIT * self.threshold
            if self.noisy:
                self._noise_test(lookback, estimator)
        return self._held(estimator)

    @property
    def cusum(self) -> float:
        """The noise test's CUSUM (:class:`NoiseCusum`; 0 before it runs)."""
        return self._cusum.value

    def _noise_test(self, lookback, estimator: FrictionEstimator) -> None:
        """The test under observation noise (once :attr:`noisy`): the :class:`NoiseCusum` of the gap
        between the full window's mean mu and that of the last ``noise_window`` samples; a detection
        is held as by the noise-free test, at the short window's estimate plus the gap's RMS. A longer
        short window scatters less, and a drop's gaps persist over steps where the scatter's do not.
        With :attr:`residual`, a detection of its test (the selected model's residual) is one too."""
        idx = lookback.recent_best_k(self.K, self.noise_window)
        if not idx.size:
            return
        self.mu_noise = top_k_mu(lookback.bank, idx, self.mean)
        rms = self._cusum.rms
        hit = self._cusum.update(getattr(estimator, "mu_bar_bank", estimator.mu_bar) - self.mu_noise)
        mu_hold = self.mu_noise + rms  # less the short window's scatter
        if self.residual is not None and lookback.best is not None:  # (both tests learn every step)
            if self.residual.update(lookback.residual(lookback.best), lookback.last_sample, estimator.mu):
                ref = estimator.mu if self._left == 0 else self._mu_ref  # the estimate before the detection
                mu_hold = min(mu_hold, ref - self.residual_step) if math.isfinite(ref) else mu_hold
                hit = True
        if hit:
            self._detect_released(mu_hold, estimator)
        else:
            self._release_check(estimator, self.mu_noise, rms)


class NoiseCusum:
    """One-sided CUSUM of a friction gap (full-window estimate less a short window's) in units of its
    running RMS (at least ``floor``): ``S = min(2 h, max(0, S + gap / rms - k))``; :meth:`update` says
    whether ``S > h``.

    Under observation noise a short window's estimate scatters as much as a drop's first steps; a
    drop's gaps persist over steps, the scatter's do not. The RMS is the plain one of the first
    :data:`WARMUP` gaps (no sum before), then forgets with time constant ``1 / RMS_RATE`` steps, each
    squared gap winsorised at 3 RMS (a drop barely raises it); the cap at ``2 h`` ends a detection within a few steps once the gaps are gone.
    """

    RMS_RATE = DropDetector.RMS_RATE
    WARMUP = DropDetector.WARMUP

    def __init__(self, k: float, h: float, floor: float = 1e-9):
        self.k, self.h, self.floor = float(k), float(h), float(floor)
        self.reset()

    def reset(self) -> None:
        """No gap seen."""
        self.value = 0.0
        """The cumulative sum ``S``."""
        self._ms: float | None = None
        self._seen = 0

    @property
    def rms(self) -> float:
        """The running RMS of the gaps so far (NaN before the first)."""
        return float("nan") if self._ms is None else max(math.sqrt(self._ms), self.floor)

    def update(self, gap: float) -> bool:
        """Add ``gap``; whether a drop is detected (``S > h``, only after the warm-up)."""
        self._seen += 1
        g2, detected = gap * gap, False
        if self._seen > self.WARMUP:  # the RMS has settled: the sum runs, the squares are winsorised
            rms = self.rms
            self.value = min(2.0 * self.h, max(0.0, self.value + gap / rms - self.k))
            detected = self.value > self.h
            g2 = min(g2, 9.0 * rms * rms)
        rate = max(self.RMS_RATE, 1.0 / self._seen)  # the plain mean during the warm-up, then forgetting
        self._ms = g2 if self._ms is None else self._ms + rate * (g2 - self._ms)
        return detected


class ResidualCusum:
    """One-sided CUSUM of the selected model's one-step lateral residual, signed with the turn.

    Under observation noise the state estimator's dynamic model has the controller's (pre-drop)
    friction, so in its first steps after a drop the filtered samples still follow the old model
    and the bank's short window lags; the filter's innovations, and with them the old model's
    residual, turn at once. On a loaded sample (``|vx omega|`` above ``load`` times ``mu g``) a
    lower friction makes the car turn less than the model predicts: ``z = -sign(omega) (e_vy /
    rms_vy + e_omega / rms_omega) / sqrt(2)`` is positive; noise leaves it zero-mean. ``S = min(h + 1,
    max(0, S + z - k))`` (``z = 0`` on other samples); :meth:`update` says whether ``S > h``. The
    cap at ``h + 1`` ends a detection about ``1 / k`` steps after the residuals are gone (a false
    alarm's hold is short); the RMS per component as :class:`NoiseCusum`'s (warm-up, forgetting,
    winsorised at 3 RMS).
    Figures: benchmarks/README.md, "An earlier drop test with few false alarms under noise".
    """

    COMPONENTS = (4, 5)
    """The residual's components: ``vy``, ``omega``."""

    RMS_RATE = DropDetector.RMS_RATE
    WARMUP = DropDetector.WARMUP

    def __init__(self, k: float, h: float, load: float, floor: float = 1e-9):
        self.k, self.h, self.load, self.floor = float(k), float(h), float(load), float(floor)
        self.reset()

    def reset(self) -> None:
        """No residual seen."""
        self.value = 0.0
        """The cumulative sum ``S``."""
        self._ms: np.ndarray | None = None
        self._seen = 0

    def update(self, residual, sample, mu: float) -> bool:
        """Add the ``residual (6,)`` of the ``sample`` ``(x_prev, u_prev, x_obs)`` at the friction estimate
        ``mu``; whether a drop is detected (``S > h``, only after the warm-up). None or non-finite: skipped."""
        if residual is None or sample is None:
            return False
        e = np.asarray(residual, np.float64)[list(self.COMPONENTS)]
        x = sample[0]
        if not (np.all(np.isfinite(e)) and math.isfinite(mu)):
            return False
        self._seen += 1
        e2, detected = e * e, False
        if self._seen > self.WARMUP:
            rms = np.maximum(np.sqrt(self._ms), self.floor)
            loaded = abs(x[3] * x[5]) > self.load * mu * G
            z = -math.copysign(1.0, x[5]) * float(np.sum(e / rms)) / math.sqrt(e.size) if loaded else 0.0
            self.value = min(self.h + 1.0, max(0.0, self.value + z - self.k))
            detected = self.value > self.h
            e2 = np.minimum(e2, 9.0 * rms * rms)
        rate = max(self.RMS_RATE, 1.0 / self._seen)
        self._ms = e2 if self._ms is None else self._ms + rate * (e2 - self._ms)
        return detected


PEAK_FACTORS = np.round(np.arange(0.5, 1.2001, 0.025), 3)
"""Factors of ``Df, Dr`` that :class:`PeakDropTest` tries on the short window (steps of 0.025)."""

PEAK_REFERENCES = ("fit", "estimate")
"""What :class:`PeakDropTest`'s factor scales: the fit's current mu, or at most the estimate before the detection."""


class PeakDropTest(_HeldDetection):
    """Drop test of the refined estimate (``[refine]`` fit, wide prior), with or without observation noise.

    The bank's short window is no reference there (with a wide prior its mu is biased), but the fit
    has learned the tyre shape: the 1-D family "the fit's model with ``Df, Dr`` scaled by ``c``"
    (:data:`PEAK_FACTORS`) is compared on the last ``samples`` samples
    (:meth:`~llampc.adaptation.fit.WindowFit.peak_scale`), the gap ``mu (1 - c)`` goes through a
    :class:`NoiseCusum`, and a detection holds the estimate at ``c mu`` plus the gap's RMS for
    ``hold`` steps after the last one (the fit's own change test, a ratio of errors, cannot see a
    drop under the noise floor, and lags one without noise). Used by the controller in every race
    with the fit (``[refine] peak_drop``). ``release`` (0: off; noisy races: ``[lookback] drop_release``)
    ends a held detection early as the look-back's noise test does, the short-window estimate being ``c mu``.
    ``reference`` (:data:`PEAK_REFERENCES`; ``[refine] peak_hold``, noisy races) is the ``mu`` of that
    short-window estimate and of the held one: the fit's current ``mu`` ("fit"), or the lower of it and
    the estimate of the step before the detection, frozen while it is held ("estimate": under a wide
    prior the fit's ``mu`` can rise across a drop while its ``c`` falls, see benchmarks/README.md, 'The
    prior-paper fit's drop response under noise'; once the fit follows the drop down, ``c`` is back
    near 1 and scales the fit's ``mu``). ``lead`` (0: none; ``[refine] peak_lead``, noisy races) holds the factor
    ``c - lead (c0 - c)`` where ``c`` has fallen from ``c0``, its value at the held detection's first
    step: the short window's factor lags a drop still going on (a lead on its fall, as the
    friction-fall margin ``[estimator] fall_window`` leads the estimate's); a false alarm's flat dip
    gets none.
    """

    RMS_FLOOR = 0.01
    """Least RMS of the gap (its resolution is ``mu`` times the factors' step: most gaps are 0)."""

    def __init__(self, samples: int, hold: int, k: float, h: float, release: int = 0, reference: str = "fit",
                 lead: float = 0.0):
        check_value("PeakDropTest samples", samples, integer(1))
        check_value("PeakDropTest hold", hold, integer(1))
        self.samples, self.hold = int(samples), int(hold)
        self._cusum = NoiseCusum(k, h, self.RMS_FLOOR)
        self.confirm: ResidualCusum | None = None
        """The residual test that confirms each detection (:meth:`confirm_with`; None: off)."""
        self.confirm_level = 1.0
        self.expect_noise(k, h, release, reference, lead)
        self.reset()

    def expect_noise(self, k: float, h: float, release: int, reference: str, lead: float) -> None:
        """The settings of a race with observation noise (``LLAController.expect_noise``; the constructor
        sets a noise-free race's the same way): the CUSUM's allowance ``k`` and threshold ``h`` (``[refine]
        peak_noise_k``, ``peak_noise_h``), the early ``release`` (``[lookback] drop_release``), the held
        mu's ``reference`` and the ``lead`` (``[refine] peak_hold``, ``peak_lead``)."""
        check_value("PeakDropTest release", release, integer(0))
        check_value("PeakDropTest reference", reference, one_of(*PEAK_REFERENCES))
        check_value("PeakDropTest lead", lead, in_range(0.0, 4.0))
        self._cusum.k, self._cusum.h = float(k), float(h)
        self.release = int(release)
        self.reference = reference
        """The ``mu`` that the factor ``c`` scales (:data:`PEAK_REFERENCES`)."""
        self.lead = float(lead)
        """The held factor is ``c - lead (c0 - c)`` (at least the smallest of :data:`PEAK_FACTORS`)."""

    def confirm_with(self, residual: "ResidualCusum | None", level: float = 1.0) -> None:
        """Confirm every detection by the fit's own residual (``[refine] peak_confirm``, races with observation
        noise): it counts only while the :class:`ResidualCusum` ``residual`` of the fit's turn-signed lateral
        residual on its newest sample (``fit.last_residual``, ``fit.last_sample``) is above ``level``; None: off."""
        check_value("PeakDropTest confirm level", level, in_range(0.0, 100.0))
        if residual is not None and not level < residual.h + 1.0:  # its CUSUM is capped at h + 1: never confirmed
            raise LlampcInputError(f"PeakDropTest confirm level {level} must be below the residual test's cap "
                                   f"h + 1 = {residual.h + 1.0} ([refine] peak_confirm_level, [lookback] "
                                   "drop_residual_h), else no detection is ever confirmed")
        self.confirm, self.confirm_level = residual, float(level)
        if residual is not None:
            residual.reset()

    def reset(self) -> None:
        """No detection, no gap seen."""
        self._cusum.reset()
        if self.confirm is not None:
            self.confirm.reset()
        self.detections = 0
        """Steps with a detection since the last reset."""
        self.active = False
        """Whether a detection is being held."""
        self._left, self._mu_hold = 0, math.inf
        self.since_detection, self._counted = math.inf, 0
        self._mu_last = self._mu_base = float("nan")  # the last step's estimate; reference "estimate"'s mu
        self._c0 = 1.0  # the factor at the held detection's first step
        self._reset_release()

    def update(self, fit, mu_fit: float, estimator: FrictionEstimator) -> float:
        """One step after ``estimator.update(mu_fit)``: test the fit's last samples, and while a
        detection is held keep ``estimator.mu`` at the conservative estimate. Returns it."""
        c = fit.peak_scale(self.samples, PEAK_FACTORS)
        if c is not None:
            rms, base = self._cusum.rms, self._base(mu_fit)
            hit = self._cusum.update(mu_fit * (1.0 - c))
            if self.confirm is not None:  # (it learns on every step)
                self.confirm.update(getattr(fit, "last_residual", None), getattr(fit, "last_sample", None),
                                    estimator.mu)
                hit = hit and self.confirm.value > self.confirm_level
            if hit:
                self._c0 = c if self._left == 0 else self._c0
                held = max(c - self.lead * max(self._c0 - c, 0.0), PEAK_FACTORS[0]) if self.lead else c
                self._detect_released(held * base + rms, estimator)
            else:
                self._release_check(estimator, c * base, rms)
        self._mu_last = self._held(estimator)
        return self._mu_last

    def _base(self, mu_fit: float) -> float:
        """The ``mu`` that ``c`` scales: ``mu_fit``, or (reference "estimate") the lower of it and the
        last step's estimate before the held detection (frozen during the hold)."""
        if self.reference == "fit":
            return mu_fit
        if self._left == 0 or not math.isfinite(self._mu_base):
            self._mu_base = self._mu_last if math.isfinite(self._mu_last) else mu_fit
        return min(mu_fit, self._mu_base)


FAMILY_GRID = np.linspace(0.3, 1.3, 101)
"""Friction factors ``g`` (times the nominal car's peaks) of :class:`FamilyFrictionEstimator`'s family."""


class FamilyFrictionEstimator:
    """Friction estimate of a one-parameter friction family, fitted on gated samples only.

    The family is the nominal car in one model structure with its peaks ``Df, Dr x g`` (``g`` on
    :data:`FAMILY_GRID`; ``B`` per axle load as the structure has it). Each accepted sample whose window
    passes the gate (``gate = (turn, brake, throttle)``: ``|vx omega| > turn x mu g`` at the sample's
    start and every drive command of the last ``window`` samples in ``(brake, throttle)``) adds every
    member's one-step error to a sum that forgets with the time constant ``memory``; the estimate is the
    argmin ``g`` (refined by a parabola through its neighbours) times the nominal ``mu``, held between
    gated samples. Why: against the multibody plant a bank's ``Df / (m g)`` reads the tyre friction
    right only in some windows (the ``stiffness`` structure: part-throttle and coasting turns), and the
    bank's other parameters pull its estimate to the prior's middle (benchmarks/README.md, "Gated family
    friction estimate"). :attr:`model_theta` is the family's model at the estimate, ``Df, Dr x g``,
    ``Bf, Br / g`` (the Oracle's rule) for the MPC.
    """

    def __init__(self, nominal, structure: str = "stiffness", memory: float = 10.0, gate=(0.25, -0.1, 0.3),
                 window: int = 25, dt: float = 0.02, weights=None, substeps: int = 1, mu0: float = 1.0):
        from .bank import ModelBank
        from .lookback import LookBack, LookBackSettings

        s = LookBackSettings(window=window, dt=dt, substeps=substeps, mu_family=structure, mu_memory=memory,
                             mu_gate=gate, **({} if weights is None else {"weights": weights}))
        if not (isinstance(mu0, (int, float)) and math.isfinite(mu0) and mu0 > 0):
            raise LlampcInputError(f"FamilyFrictionEstimator mu0 must be finite and > 0, got {mu0!r}")
        theta = np.array(nominal.theta, float)[None, :].repeat(FAMILY_GRID.size, axis=0)
        theta[:, [4, 5]] *= FAMILY_GRID[:, None]
        if structure == "dynamic":  # B per peak force: the stiffness stays when B moves as 1 / g
            theta[:, [0, 1]] /= FAMILY_GRID[:, None]
        bank = ModelBank(theta, 0, (structure,), nominal.fixed)
        self._lb = LookBack(bank, window=1, weights=s.weights, backend="numpy", dt=s.dt, substeps=s.substeps)
        self.settings = s
        self.nominal, self.mu0 = nominal, float(mu0)
        self._lam = math.exp(-s.dt / s.mu_memory)
        self._mu_nominal = float(nominal.mu)
        self.reset()

    @classmethod
    def from_lookback(cls, lookback, nominal, mu0: float = 1.0) -> "FamilyFrictionEstimator":
        """The estimator of ``lookback.settings`` (``mu_family``, ``mu_memory``, ``mu_gate``, the window,
        weights, step and substeps)."""
        s = lookback.settings
        return cls(nominal, s.mu_family, s.mu_memory, s.mu_gate, s.window, s.dt, s.weights, s.substeps, mu0)

    def reset(self) -> None:
        """Back to ``mu0``: no sample seen, the error sum empty."""
        self._lb.reset()
        self._sum = np.zeros(FAMILY_GRID.size)
        self._d = np.full(self.settings.window, np.nan)
        self._pos = 0
        self._seen = -1  # the look-back's count at the last sample used
        self.mu = self.mu0
        """The current estimate."""
        self.mu_bar: float | None = None
        """The last fitted estimate (None before the first gated sample)."""
        self.mu_std = float("nan")
        """No spread (the interface of :class:`FrictionEstimator`)."""
        self.model_theta: np.ndarray | None = None
        """The family's ``theta (8,)`` at the estimate (the Oracle's rule; None before the first fit)."""
        self.n_gated = 0
        """Gated samples since the last reset."""

    def gated(self, x_prev) -> bool:
        """Whether the window ending with the last sample (start state ``x_prev``) passes the gate."""
        turn, brake, throttle = self.settings.mu_gate
        d = self._d
        return (bool(np.all(np.isfinite(d))) and abs(x_prev[3] * x_prev[5]) > turn * self.mu * 9.81
                and float(d.min()) > brake and float(d.max()) < throttle)

    def update_from(self, lookback) -> float:
        """One step with the look-back's last accepted sample (:attr:`LookBack.last_sample`; each sample
        once): forget, add the family's errors when gated, refit; the estimate is held otherwise."""
        self._sum *= self._lam
        sample = None if lookback.last_rejected else lookback.last_sample
        if sample is None or lookback.count == self._seen:  # no new sample since the last call
            return self.mu
        self._seen = lookback.count
        x_prev, u_prev, x_obs = sample
        self._d[self._pos] = u_prev[0]
        self._pos = (self._pos + 1) % self._d.size
        self._lb.update(x_prev, u_prev, x_obs)
        if not self.gated(x_prev):
            return self.mu
        e = self._lb.window_errors
        if not np.all(np.isfinite(e)):
            return self.mu
        self._sum += e
        self.n_gated += 1
        return self._fit()

    def _fit(self) -> float:
        j = int(np.argmin(self._sum))
        g = float(FAMILY_GRID[j])
        if 0 < j < FAMILY_GRID.size - 1:  # the parabola through the argmin and its neighbours
            a, b, c = self._sum[j - 1: j + 2]
            den = a - 2.0 * b + c
            if den > 0:
                g += 0.5 * (a - c) / den * float(FAMILY_GRID[1] - FAMILY_GRID[0])
        self.mu_bar = self.mu = g * self._mu_nominal
        th = np.array(self.nominal.theta, float)
        th[[4, 5]] *= g
        th[[0, 1]] /= g
        self.model_theta = th
        return self.mu
