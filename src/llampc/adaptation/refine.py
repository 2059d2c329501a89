"""Refinement of the look-back's estimate for an honest (wide) prior: the ``[refine]`` settings, and
method ``"particles"``, a particle filter over the bank's parameter sets (method ``"fit"``, the
default, a local least-squares fit from the bank's selection, is :mod:`llampc.adaptation.fit`).

With a wide prior (``[bank] prior = "paper"``) a fixed bank's window argmin finds models whose wrong
peak force ``D`` is compensated by wrong shape factors ``B, C`` (while the tyres are not saturated only
``B C D`` is identifiable), and more models make it worse. The remedy here keeps the information of
several windows instead of only the last one. Method ``"particles"``: the bank becomes a population
of particles resampled around the models that predicted well, so that the shape factors learned are
kept while ``Df, Dr`` are tracked. Each model keeps a score ``S_j``, the sum of its one-step errors
forgotten with time constant ``memory``. Every step after the first ``W`` samples the ``1 / W`` of the
*refined* rows with the worst score are replaced:

* weights ``w_j = exp(-(S_j - S_min) / (2 s^2))`` with ``s^2 = temperature * S_min / n`` (``n`` the
  samples the score holds: the one-step error level of the best model);
* parents drawn from ``w`` over the whole bank (systematic resampling, the seeded generator);
* children: the parent's ``theta`` with log-normal jitter (``jitter_shape`` for ``Bf, Br, Cf, Cr, Cr0,
  Cr2``, slow; ``jitter_peak`` for ``Df, Dr``, fast; at least ``bandwidth`` times the parents' spread);
  a fraction ``respread`` instead get ``Df, Dr`` scaled by one common factor drawn so that ``Df`` is
  uniform over the prior (a sudden friction drop is caught with the learned shape); clipped into the
  prior box;
* a replaced model *inherits its parent's window and score* (ring column, sum, exclusion count:
  exact bookkeeping; an approximation of the child's own errors until they have left the window).

The first ``reserve`` fraction of the rows is never replaced: a fixed sample of the whole prior that
can always become a parent. The estimate (:class:`Posterior`) is the ``w``-weighted mean and standard
deviation of ``mu`` (and the mean ``theta`` for the MPC) over the refined rows. Everything is drawn
from the generator passed in (seeded by the race), so a race is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import LlampcInputError
from ..settings import (
    in_range,
    integer,
    non_negative,
    one_of,
    positive,
    setting,
    validate,
)

SHAPE = np.array([True, True, True, True, False, False, True, True])
"""Which entries of ``theta`` (order ``Bf, Br, Cf, Cr, Df, Dr, Cr0, Cr2``) are the slow shape ones."""


@dataclass(frozen=True)
class RefineSettings:
    """The ``[refine]`` table of a race: bank refinement and the posterior friction estimate."""

    method: str = setting("fit", "'particles': resample the bank around good models (below); 'fit': a "
                                       "fixed bank as the global search and one Levenberg-Marquardt step per "
                                       "sample from its selection over the last 'buffer' samples "
                                       "(llampc.adaptation.fit)", check=one_of("particles", "fit"))
    buffer: int = setting(150, "fit: samples kept for the least-squares fit", check=integer(10, 100_000))
    damping: float = setting(1e-2, "fit: initial Levenberg-Marquardt damping", check=positive)
    warmup: int = setting(25, "fit: samples before the controller uses the fit (before: the bank's top-K "
                              "estimate, the model of start_model)", check=integer(0, 100_000))
    trust: float = setting(0.05, "fit: the controller uses the fit only while its mu_std is below this (else "
                                 "the bank's top-K estimate and model; before the first trusted sample the "
                                 "model of start_model)", check=positive)
    start_model: str = setting("nominal", "the MPC's model at the start, until the estimate is trusted: 'nominal' (the "
                                          "vehicle's nominal parameters, as the paper's for the first W samples: the "
                                          "launch does not load the tyres, and under a wide prior the bank's top-K "
                                          "model is a high-grip, wrong-shape one) and the planner on the estimator's "
                                          "mu0 (the nominal friction); 'bank' (the bank's top-K model and estimate)",
                               check=one_of("nominal", "bank"))
    start_samples: int = setting(50, "start_model 'nominal': the start ends once the estimate has been trusted on "
                                     "this many consecutive samples (a fit trusted on launch data alone can be "
                                     "far off: see benchmarks/README.md, 'The start after the adaptive RTI')",
                                 check=integer(1, 100_000))
    start_samples_noisy: int = setting(25, "start_model 'nominal', races with observation noise: start_samples there. "
                                           "Under noise the fit's spread crosses the trust bar back and forth, so 50 "
                                           "consecutive trusted samples took up to 3.5 s, and no drop test runs during "
                                           "the start (benchmarks/README.md, 'A shorter start under noise')",
                                       check=integer(1, 100_000))
    untrusted: str = setting("hold", "fit: once the start is over, what the controller uses on a step whose fit is not "
                                     "trusted (mu_std above trust): 'hold' (the last trusted model and the "
                                     "estimator's mu: under a wide prior the "
                                     "bank's top-K estimate is biased high, see benchmarks/README.md, 'The fit "
                                     "under noise'), or 'bank' (the bank's top-K estimate and model, as before "
                                     "2026-12-17)", check=one_of("hold", "bank"))
    peak_drop: str = setting("always", "fit: the peak-force drop test of the refined estimate (PeakDropTest on "
                                       "WindowFit.peak_scale, the look-back's drop_noise_* settings: the estimate "
                                       "drops at once when a scaling of the fit's peak forces predicts the last "
                                       "samples better): 'always', or 'noisy' (only in races with observation "
                                       "noise, as before 2026-12-17)", check=one_of("always", "noisy"))
    peak_model: str = setting("noisy", "fit: while a detection of the peak-force drop test holds the planner's mu, "
                                       "the NMPC's model gets its Df, Dr scaled down to that mu (else it keeps the "
                                       "fit's, possibly high, peaks): 'noisy' (only in races with observation noise: "
                                       "with peak_hold 'estimate' and peak_lead 1 it keeps the noisy races on the "
                                       "track, benchmarks/README.md, 'The prior-paper fit's drop response under "
                                       "noise'), 'always' or 'never' (alone it measured no better under noise: 'The "
                                       "drop response under noise')", check=one_of("noisy", "always", "never"))
    peak_refit: str = setting("never", "fit: on a detection of the peak-force drop test, scale the fit's own Df, Dr by "
                                       "its factor at once and fit Df, Dr alone for 'memory' steps, the shape held "
                                       "(WindowFit.rescale_peaks; the NMPC's model drops too): 'never' (measured worse "
                                       "under noise: benchmarks/README.md, 'The drop response under noise'), "
                                       "'noisy' (only in races with observation noise) or 'always'",
                            check=one_of("noisy", "always", "never"))
    peak_hold: str = setting("estimate", "fit, races with observation noise: the mu that the peak-force drop test's factor c "
                                    "scales in its held estimate c mu + RMS (and in its release): 'fit' (the fit's "
                                    "current mu) or 'estimate' (at most the estimate of the step before the detection, "
                                    "frozen while held: under the wide prior the fit's mu rises across a drop while c falls; "
                                    "benchmarks/README.md, 'The prior-paper fit's drop response under noise'); "
                                    "noise-free races always 'fit'", check=one_of("fit", "estimate"))
    peak_lead: float = setting(1.0, "fit, races with observation noise: the peak-force drop test holds the factor "
                                    "c - peak_lead (c0 - c) instead of its c (at least 0.5), c0 its factor at the held "
                                    "detection's first step: its short window's factor lags a drop still going on "
                                    "(benchmarks/README.md, 'The prior-paper fit's drop response under noise'); 0: "
                                    "none; noise-free races always 0",
                               check=in_range(0.0, 4.0))
    peak_noise_k: float = setting(0.5, "fit, races with observation noise: the peak-force drop test's CUSUM allowance "
                                       "(noise-free races: the look-back's drop_noise_k)", check=in_range(0.0, 100.0))
    peak_noise_h: float = setting(2.0, "fit, races with observation noise: the peak-force drop test's CUSUM threshold "
                                       "(noise-free races: the look-back's drop_noise_h; the early release "
                                       "drop_release makes a low one affordable: benchmarks/README.md, 'A drop test "
                                       "under noise whose false alarms cost a few steps')", check=in_range(0.0, 1000.0, lo_open=True))
    peak_confirm: bool = setting(True, "fit, races with observation noise: a detection of the peak-force drop test counts "
                                       "only while the CUSUM of the fit's own turn-signed lateral residual "
                                       "(ResidualCusum with [lookback] drop_residual_k, drop_residual_h, "
                                       "drop_residual_load; off when drop_residual_h is 0) is above peak_confirm_level: "
                                       "the factor's false alarms come with zero-mean residuals, a drop with the car "
                                       "turning less than the fit predicts (benchmarks/README.md, 'The prior-paper peak "
                                       "test confirmed by the fit's residual'); noise-free races never")
    peak_confirm_level: float = setting(1.0, "fit, races with observation noise, peak_confirm: the residual CUSUM's "
                                             "level [RMS] above which a detection counts (its cap is drop_residual_h + 1)",
                                        check=in_range(0.0, 100.0))
    bank_drop: bool = setting(False, "fit: the look-back's friction-drop detector (its drop_* settings, a short window "
                                     "of the bank) also runs on the refined estimate: a detection holds the planner's "
                                     "mu as without the fit, and the NMPC's model gets its Df, Dr scaled down to it",
                              check=lambda v: None if isinstance(v, bool) else "must be true or false")
    lm_every: int = setting(3, "fit: while the estimate is trusted, take the Levenberg-Marquardt step on every "
                               "this many samples only (the others only check for a friction change and for the "
                               "bank's selection, no Jacobian); 1: every sample", check=integer(1, 1000))
    recent: int = setting(5, "fit: samples compared with the older ones to detect a friction change (only "
                             "once the estimate has been trusted: before, there is no learned shape to hold)",
                          check=integer(1, 10_000))
    change: float = setting(20.0, "fit: a change is detected when the recent samples' mean error is this many "
                                  "times the older ones'", check=positive)
    hold_memory: float = setting(0.2, "fit: after a detected change, the samples' time constant is this times "
                                      "memory while Df, Dr alone are fitted", check=in_range(0.0, 1.0, lo_open=True))
    jump: float = setting(0.25, "fit: restart from the bank's selection when its error over the buffer is below "
                                "this fraction of the fit's", check=in_range(0.0, 1.0, lo_open=True))
    damping_max: float = setting(1.0, "fit: largest damping (after failed steps; small enough that a friction "
                                      "change is followed at once)", check=positive)
    enabled: bool = setting(False, "refine the bank each step around the models that predicted well, and "
                                   "estimate mu as the likelihood-weighted posterior mean (false: a fixed bank "
                                   "and the top-K estimate, as in the paper)")
    reserve: float = setting(0.1, "fraction of the bank never replaced: a fixed sample of the whole prior",
                             check=in_range(0.0, 1.0, hi_open=True))
    respread: float = setting(0.2, "fraction of the new models whose Df, Dr are redrawn over the prior (one "
                                   "common factor), so a sudden friction drop is caught", check=in_range(0.0, 1.0))
    jitter_shape: float = setting(0.01, "log-normal jitter of Bf, Br, Cf, Cr, Cr0, Cr2 per replacement",
                                  check=non_negative)
    jitter_peak: float = setting(0.02, "log-normal jitter of Df, Dr per replacement", check=non_negative)
    temperature: float = setting(4.0, "likelihood temperature: s^2 = temperature x (best score) / (samples "
                                      "in the score)", check=positive)
    bandwidth: float = setting(0.2, "jitter of at least this times the population's weighted spread of log theta "
                                    "(kernel smoothing: wide while the population is, narrow once it has "
                                    "converged)", check=non_negative)
    memory: float = setting(25.0, "time constant [steps]: fit: of the sample weights exp(-age / memory); "
                                  "particles: of each model's score, an exponentially forgotten sum of its "
                                  "one-step errors", check=positive)
    error_cap: float = setting(1e3, "one-step errors above this (diverged models) count as this in the score",
                               check=positive)

    def __post_init__(self):
        validate(self)


@dataclass(frozen=True)
class Posterior:
    """The weighted estimate over the refined models: ``mu``, its standard deviation ``mu_std`` and
    the mean ``theta (8,)``."""

    mu: float
    mu_std: float
    theta: np.ndarray


def log_weights(e: np.ndarray, window: int, temperature: float) -> np.ndarray:
    """``-(e - e_min) / (2 s^2)`` with ``s^2 = temperature e_min / window`` (``-inf`` for non-finite ``e``)."""
    e_min = float(np.min(e))
    if not np.isfinite(e_min):
        return np.full(e.shape, -np.inf)
    s2 = temperature * max(e_min, 1e-300) / window
    with np.errstate(invalid="ignore", over="ignore"):
        out = (e - e_min) * (-0.5 / s2)
    out[~np.isfinite(e)] = -np.inf
    return out


def systematic(w: np.ndarray, m: int, u0: float) -> np.ndarray:
    """``m`` indices drawn from the weights ``w`` (>= 0, not all 0) by systematic resampling with offset
    ``u0`` in ``[0, 1)``."""
    c = np.cumsum(w)
    pos = (u0 + np.arange(m)) * (c[-1] / m)
    return np.minimum(np.searchsorted(c, pos, side="right"), w.size - 1)


class BankRefiner:
    """Refines a :class:`~llampc.adaptation.LookBack`'s bank (see the module docstring).

    Parameters
    ----------
    settings : :class:`RefineSettings`.
    box : ``(lo (8,), hi (8,))``: the prior in absolute units (``BankBounds.box``).
    rng : the seeded generator of every draw.
    """

    def __init__(self, settings: RefineSettings, box, rng: np.random.Generator):
        if not isinstance(rng, np.random.Generator):
            raise LlampcInputError("BankRefiner: rng must be a numpy.random.Generator")
        self.settings = settings
        self.lo, self.hi = (np.asarray(b, np.float64) for b in box)
        self.rng = rng
        s = settings
        self._jitter = np.where(SHAPE, s.jitter_shape, s.jitter_peak)
        self._lambda = float(np.exp(-1.0 / s.memory))
        self.posterior: Posterior | None = None
        """The last estimate (``None`` before the window is full)."""
        self.reset()

    def reset(self) -> None:
        """Forget the scores (the bank itself is the look-back's)."""
        self._score = None
        self._samples = 0
        self.posterior = None

    def children(self, theta_parents: np.ndarray, spread: np.ndarray) -> np.ndarray:
        """Jittered copies of the parents' ``theta (m, 8)`` (log-normal, ``max(jitter, bandwidth x
        spread)`` per parameter, ``spread`` the std of ``log theta`` over the parents: a weighted
        sample of the population), ``Df, Dr`` of a ``respread`` fraction redrawn."""
        m = theta_parents.shape[0]
        sd = np.maximum(self._jitter, self.settings.bandwidth * spread)
        out = theta_parents * np.exp(sd * self.rng.standard_normal((m, 8)))
        k = int(round(self.settings.respread * m))
        if k:
            pick = self.rng.choice(m, k, replace=False)
            f = self.rng.uniform(self.lo[4], self.hi[4], k) / out[pick, 4]
            out[pick, 4] *= f
            out[pick, 5] *= f
        return np.clip(out, self.lo, self.hi)

    @property
    def ready(self) -> bool:
        """Whether the estimate is used (once the window is full)."""
        return self.posterior is not None

    def observe(self, look, x_prev=None, u_prev=None, x_obs=None) -> Posterior | None:
        """:meth:`step` after the look-back ``look`` has taken a sample (the sample itself is in its ring)."""
        return self.step(look)

    def _update_scores(self, look) -> None:
        row = look.newest_errors
        if self._score is None:
            self._score = np.zeros(row.size)
        lam = self._lambda
        np.multiply(self._score, lam, out=self._score)
        self._score += np.minimum(np.where(np.isfinite(row), row, np.inf), self.settings.error_cap)
        self._samples += 1

    def step(self, look) -> Posterior:
        """Score the newest sample of ``look``, replace the worst ``1 / W`` of the refined models by
        children of good ones and return the posterior estimate (call once per accepted sample, from
        the first one on; the estimate is ``None`` until the window is full)."""
        self._update_scores(look)
        if not look.ready:
            self.posterior = None
            return None
        n, window = look.bank.n, look.window
        first = int(np.ceil(self.settings.reserve * n))
        n_eff = min(self._samples, 1.0 / (1.0 - self._lambda))
        w = np.exp(log_weights(self._score, n_eff, self.settings.temperature))
        m = min(-(-(n - first) // window), n - first)
        if m and w.sum() > 0:
            rows = first + np.argpartition(-self._score[first:], m - 1)[:m] if m < n - first else np.arange(first, n)
            rows.sort()
            parents = systematic(w, m, float(self.rng.random()))
            tp = look.bank.theta[parents]
            look.replace_models(rows, self.children(tp, np.log(tp).std(axis=0)), parents)
            self._score[rows] = self._score[parents]
            w[rows] = w[parents]
        self.posterior = self._estimate(look.bank, w, first)
        return self.posterior

    @staticmethod
    def _estimate(bank, w: np.ndarray, first: int) -> Posterior:
        wr = w[first:]
        tot = wr.sum()
        if not tot > 0:
            return Posterior(float("nan"), float("nan"), np.full(8, np.nan))
        p = wr / tot
        mu = bank.mu[first:]
        m = float(np.einsum("i,i->", p, mu))  # einsum, not BLAS: no thread pool on the hot path
        sd = float(np.sqrt(max(np.einsum("i,i->", p, (mu - m) ** 2), 0.0)))
        return Posterior(m, sd, np.einsum("i,ij->j", p, bank.theta[first:]))
