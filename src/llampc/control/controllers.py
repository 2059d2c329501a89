"""Controllers: one interface, ``reset(x0)`` then ``step(observation) -> u``, plus diagnostics.

All of them share the same machinery (one :class:`~llampc.control.mpc.NMPC` solver, the same
:class:`~llampc.planning.reference.Planner`); they differ only in where the prediction model's
parameters and the friction estimate come from:

* ``lla``: LLA-MPC (paper, Algorithm 1). Every step the model bank predicts the step just taken,
  the look-back window selects the best model (nominal model for k < W), its ``theta`` goes to the
  NMPC and its ``mu = (Df + Dr)/(m g)``, exponentially smoothed, to the planner.
* ``oracle``: the plant's true current parameters and true mu at every step.
* ``nominal``: the nominal ORCA model and nominal mu, no adaptation.
* ``apacrace``: see :mod:`llampc.control.apacrace`.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..adaptation.fit import PeakCorrection
from ..adaptation.friction import DropDetector, PeakDropTest, ResidualCusum
from ..settings import check_value, integer, setting, validate
from ..vehicle import ORCA, VehicleParams, friction_coefficient


@dataclass(frozen=True)
class Truth:
    """What the plant knows and only the Oracle may read: the true ``theta (8,)`` and mu now, and
    the plant's nominal parameters ``base`` (geometry, mass, motor)."""

    theta: np.ndarray
    mu: float
    base: VehicleParams = ORCA

    @property
    def params(self) -> VehicleParams:
        """The true parameters as a :class:`VehicleParams` (built on access, off the hot path)."""
        return self.base.with_theta(self.theta)


@dataclass(frozen=True)
class Observation:
    """What a controller sees at step ``k``: time ``t`` [s], measured state ``x (6,)``, the input
    ``u_prev (2,)`` actually applied over the previous step, and (for the Oracle only) ``truth``."""

    t: float
    x: np.ndarray
    u_prev: np.ndarray
    truth: Truth | None = None


@dataclass
class StepDiagnostics:
    """Per-step diagnostics of a controller (the race runner records them)."""

    mu_est: float = float("nan")
    mu_std: float = float("nan")
    """Spread (standard deviation) of the friction estimate: of the posterior with bank refinement,
    else of ``mu`` over the K best models of the window; NaN where none is computed."""
    model_index: int = -1
    mpc_cost: float = float("nan")
    mpc_success: bool = True
    mpc_status: str = ""
    fallback: str = "none"
    sample_rejected: bool = False
    obs_substituted: bool = False
    """Whether non-finite components of the observed state were replaced by the last plan's prediction
    (or the last finite observation) before the planner and the NMPC."""
    deviation: float = float("nan")
    """Signed lateral distance of the car to the race line [m] (left > 0)."""
    v_ref: float = float("nan")
    """Reference speed at the car's position [m/s]."""
    timings: dict = field(default_factory=dict)
    """Seconds spent per phase: ``bank``, ``window``, ``planner``, ``mpc``, ``other``."""


class Controller(ABC):
    """Common interface of every controller."""

    name: str = "controller"
    needs_truth: bool = False

    @abstractmethod
    def reset(self, x0: np.ndarray) -> None:
        """Start a new race from state ``x0``."""

    @abstractmethod
    def step(self, obs: Observation) -> np.ndarray:
        """The input ``u = [d, delta]`` to apply over the next period."""

    @property
    @abstractmethod
    def diagnostics(self) -> StepDiagnostics:
        """Diagnostics of the last step."""

    def wait_ready(self, timeout: float | None = None) -> None:  # noqa: B027 - an optional hook: a no-op by default
        """Block until background set-up work (a JIT compile of the NMPC's QP builder or of LLA-MPC's local
        correction) is done.
        Never needed for correct results (the interpreted builder gives the same ones); benchmarks
        call it so that every timed step runs compiled."""

    def prepare_next(self) -> None:  # noqa: B027 - an optional hook: a no-op by default
        """Preparation phase: the part of the next step's work that does not need the next observation
        (LLA-MPC: the bank's one-step prediction from this step's observation and input,
        :meth:`~llampc.adaptation.LookBack.prepare`), done now, while the caller waits for the next
        observation, so that the next :meth:`step` (the feedback phase: observation in, input out) is
        shorter. As in real-time iteration MPC, call it after :meth:`step` has returned the input and
        before the next :meth:`step`. Optional: without it the next step does the same work itself,
        with bit-identical results. No-op by default."""


class MPCController(Controller):
    """A controller made of a parameter/friction source, the planner and the NMPC.

    Subclasses implement :meth:`adapt`, returning ``(p, mu, model_index)``: the prediction-model
    parameter vector for the NMPC, the friction estimate for the planner, and an index for the
    trace (-1 when not from a bank).
    """

    def __init__(self, nmpc, planner):
        self.nmpc = nmpc
        self.planner = planner
        self._diag = StepDiagnostics()
        self.failures = 0
        self._x_pred = None   # the state the last plan predicts for the next observation
        self.model_theta = None
        """The prediction-model parameters ``theta (8,)`` of the last step (a state estimator's model)."""

    @property
    def diagnostics(self) -> StepDiagnostics:
        return self._diag

    def wait_ready(self, timeout: float | None = None) -> None:
        for nmpc in {id(n): n for n in self.nmpcs()}.values():
            nmpc.wait_jit(timeout)

    def nmpcs(self) -> list:
        """The NMPC solvers this controller may use."""
        return [self.nmpc]

    def prepare_next(self) -> None:
        """Preparation phase: the NMPC's (:meth:`~llampc.control.mpc.NMPC.prepare`)."""
        prepare = getattr(self.nmpc, "prepare", None)
        if prepare is not None:
            prepare()

    def reset(self, x0: np.ndarray) -> None:
        self.planner.reset()
        self.nmpc.reset()
        self.failures = 0
        self._x_pred = np.array(x0, float)

    @abstractmethod
    def adapt(self, obs: Observation, diag: StepDiagnostics) -> tuple[np.ndarray, float, int]:
        """Parameters for the NMPC, friction estimate, model index (fills ``diag.timings``)."""

    def step(self, obs: Observation) -> np.ndarray:
        t_start = time.perf_counter()
        diag = StepDiagnostics()
        timings = diag.timings
        p, mu, index = self.adapt(obs, diag)
        self.model_theta = np.array(p, float)
        t0 = time.perf_counter()
        x = np.asarray(obs.x, float)
        if not np.all(np.isfinite(x)):  # never feed NaN to the planner / NMPC: use the prediction
            pred = self._x_pred if self._x_pred is not None else np.zeros(6)
            x = np.where(np.isfinite(x), x, pred)
            diag.obs_substituted = True
        # the spread only where there is one (PlannerSettings.mu_quantile; other planners take x, mu)
        ref = (self.planner.reference(x, mu, diag.mu_std) if math.isfinite(diag.mu_std)
               else self.planner.reference(x, mu))
        t1 = time.perf_counter()
        res = self.nmpc.solve(x, obs.u_prev, ref.xy, ref.corridor, p)
        t2 = time.perf_counter()
        x_next = np.asarray(res.x[1], float) if res.x is not None and len(res.x) > 1 else None
        self._x_pred = x_next if x_next is not None and np.all(np.isfinite(x_next)) else x
        timings["planner"] = t1 - t0
        timings["mpc"] = t2 - t1
        diag.mu_est, diag.model_index = float(mu), int(index)
        diag.deviation, diag.v_ref = float(ref.e0), float(ref.v[0])
        diag.mpc_cost, diag.mpc_success = float(res.cost), bool(res.success)
        diag.mpc_status, diag.fallback = str(res.status), str(res.fallback)
        if not res.success:
            self.failures += 1
        timings["other"] = max(0.0, (t2 - t_start) - sum(timings.values()))
        self._diag = diag
        return np.asarray(res.u[0], float)


class NominalController(MPCController):
    """MPC with the nominal model and nominal mu; no adaptation."""

    name = "nominal"

    def __init__(self, nmpc, planner, params: VehicleParams = ORCA):
        super().__init__(nmpc, planner)
        self.theta = params.theta
        self.mu = float(params.mu)

    def adapt(self, obs, diag):
        return self.theta, self.mu, -1


@dataclass(frozen=True)
class OracleSettings:
    """Settings of the Oracle baseline (table ``[oracle]``)."""

    truth_delay: int = setting(0, "control steps by which the Oracle's knowledge of the plant's parameters lags "
                                  "the plant: each step it predicts and plans with the truth of that many steps "
                                  "before (the first truth until then). 0: the paper's Oracle. A bound on what a "
                                  "friction estimator with that detection lag can do (benchmarks/README.md, 'An "
                                  "Oracle that learns the drop late')", check=integer(0, 10_000))

    def __post_init__(self):
        validate(self)


class OracleController(MPCController):
    """MPC that knows the plant's true current parameters and true mu at every step, or (``truth_delay``,
    :class:`OracleSettings`) those of ``truth_delay`` steps before."""

    name = "oracle"
    needs_truth = True

    def __init__(self, nmpc, planner, truth_delay: int = 0):
        super().__init__(nmpc, planner)
        check_value("OracleController truth_delay", truth_delay, integer(0))
        self.truth_delay = int(truth_delay)
        self._truths: deque = deque(maxlen=self.truth_delay + 1)  # the last truth_delay + 1 truths

    def reset(self, x0: np.ndarray) -> None:
        super().reset(x0)
        self._truths.clear()

    def adapt(self, obs, diag):
        if obs.truth is None:
            raise ValueError("the oracle controller needs the plant's truth in each observation")
        if self.truth_delay == 0:
            return obs.truth.theta, float(obs.truth.mu), -1
        self._truths.append((np.array(obs.truth.theta, float), float(obs.truth.mu)))
        theta, mu = self._truths[0]  # the oldest: truth_delay steps before (the first one until then)
        return theta, mu, -1


class LLAController(MPCController):
    """LLA-MPC: look-back model selection from a bank, look-ahead NMPC with the selected model.

    Parameters
    ----------
    lookback: a :class:`~llampc.adaptation.LookBack` over the model bank.
    estimator: a :class:`~llampc.adaptation.FrictionEstimator` (initial mu = 1, paper).
    nominal: parameters used while fewer than W samples are in the window.
    model_top_k: the MPC's parameters are the mean ``theta`` of the ``model_top_k`` best models of
    the window (1: the selected model, as in the paper; :meth:`~llampc.adaptation.LookBack.mean_model`,
    by default a geometric mean of the tyre factors). The best models all predicted the window
    about as well; their mean is a smoother, less noisy choice than the single argmin, whose
    identity can change from step to step.
    refiner: an optional refiner (:class:`~llampc.adaptation.fit.WindowFit` or
    :class:`~llampc.adaptation.refine.BankRefiner`): the friction estimate (smoothed by ``estimator``)
    and the MPC's parameters are its estimate (``model_top_k`` is then not used). Its work on a step's
    sample runs in :meth:`prepare_next` (or, without it, at the start of the next step), so a step
    uses the estimate of the samples before its own. Until its estimate is first trusted (with the
    refiner's ``start_model = "nominal"``: on ``start_samples`` consecutive steps) the planner gets,
    with ``start_model = "nominal"``, the estimator's ``mu0`` and the NMPC ``nominal`` (as the paper's
    first W samples), else the bank's estimate and model. After the start, a step whose refined
    estimate is not trusted keeps the last trusted model and the estimator's ``mu`` (the refiner's
    ``untrusted = "hold"``; its drop test still runs) or takes the bank's (``"bank"``).

    Preparation phase (:meth:`prepare_next`): when ``lookback.prepare_ahead`` (by default with the C
    kernel), ``lookback.prepare(x_k, u_applied)`` (only when the observation ``x_k`` was accepted;
    ``u_applied`` = ``u`` clipped to the box and steering-rate limits, as the plant applies it): the
    bank's prediction for the next step's look-back, so that the next step only compares it with
    ``x_{k+1}`` (bit-identical results; used only when the next ``u_prev`` is bitwise ``u_applied``).
    """

    name = "lla"

    def __init__(self, nmpc, planner, lookback, estimator, nominal: VehicleParams = ORCA, model_top_k: int = 1,
                 refiner=None):
        super().__init__(nmpc, planner)
        self.refiner = refiner
        self._pending = None  # the sample the refiner has not seen yet
        self._trusted = False  # whether the start is over (the refiner's estimate used since the reset)
        self._ready_run = 0  # consecutive steps with the refiner's estimate trusted
        rs = getattr(refiner, "settings", None)
        self._start_nominal = getattr(rs, "start_model", "bank") == "nominal"
        self._start_samples = int(getattr(rs, "start_samples", 1)) if self._start_nominal else 1
        self._hold_untrusted = getattr(rs, "untrusted", "bank") == "hold"
        self._theta_trusted = None  # the refiner's last trusted model ([refine] untrusted = "hold")
        self._peak_refit = getattr(rs, "peak_refit", "never") == "always"  # "noisy": set in expect_noise
        self._peak_model = getattr(rs, "peak_model", "never") == "always"
        self._bank_drop = bool(getattr(rs, "bank_drop", False))
        check_value("LLAController: model_top_k", model_top_k, integer(1))
        self.model_top_k = int(model_top_k)
        self.lookback = lookback
        self.estimator = estimator
        self.drop = (DropDetector.from_lookback(lookback, estimator.K) if hasattr(lookback, "settings")
                     and hasattr(estimator, "K") else None)
        """The friction-drop detector of the look-back's ``drop_*`` settings (None when off)."""
        self.peak_drop: PeakDropTest | None = None
        """The refined estimate's drop test (``[refine] peak_drop``, :meth:`expect_noise`; None: off)."""
        if getattr(rs, "peak_drop", "noisy") == "always":
            self._add_peak_drop()
        self.nominal_theta = nominal.theta
        # the slow estimate and the friction-scaled model are the bank estimate's: not with mu_family
        ls = getattr(lookback, "settings", None) if hasattr(estimator, "K") else None
        self._model_estimate = getattr(ls, "model_friction", "window") == "estimate"
        self._gamma_drop = float(getattr(ls, "mu_gamma_drop", 0.0))
        self._gamma_bank = float(getattr(ls, "mu_gamma", 0.0)) or None  # [lookback] mu_gamma; None: the estimator's
        self._fast_steps = int(getattr(ls, "drop_hold", 0)) + int(getattr(lookback, "window", 0))
        self.correction = PeakCorrection.from_lookback(lookback) if ls is not None and refiner is None else None
        """The local correction of the bank's model and raw estimate (``[lookback] mu_correct``; None: off)."""
        self.model_holds_detection = True
        """Whether the MPC's model friction (``model_friction = "estimate"``) is the drop detector's held
        estimate during a detection, or the smoothed one (``[estimator] model_detection``, noisy races)."""
        self._x_prev = None
        self._u_last = None        # the input of the last step, until prepare_next uses it
        self._u_prev_obs = None    # that step's observed previous input (the rate limit's reference)

    @property
    def reports_spread(self) -> bool:
        """Whether the race records the estimate's spread (trace column ``mu_std``): with the bank
        refiner or a planner ``mu_quantile`` other than 0.5."""
        q = getattr(getattr(self.planner, "settings", None), "mu_quantile", 0.5)
        return self.refiner is not None or q != 0.5

    def step(self, obs):
        u = super().step(obs)
        self._u_last = u.copy()  # the caller may change its array before prepare_next
        return u

    def prepare_next(self):
        if self.refiner is not None:
            self._refine_pending()
        u, self._u_last = self._u_last, None
        super().prepare_next()
        if u is None or self._x_prev is None or not getattr(self.lookback, "prepare_ahead", False):
            return
        # the plant applies u clipped to the box and steering-rate limits; prepare for exactly that
        # input (the next observation's u_prev), else the prediction would not match and be dropped
        u_prev = self._u_prev_obs
        u_applied = (self.nmpc.limits.clip(u, u_prev, self.nmpc.settings.Ts) if np.all(np.isfinite(u_prev))
                     else u)
        self.lookback.prepare(self._x_prev, u_applied)  # _x_prev: this step's accepted observation

    def expect_noise(self) -> None:
        """The race observes the state through noise (its state estimator runs): the drop detector's
        noise test may run (:meth:`~llampc.adaptation.friction.DropDetector.expect_noise`), and with a
        refiner that has :meth:`~llampc.adaptation.fit.WindowFit.peak_scale` its estimate gets the
        drop test :class:`~llampc.adaptation.friction.PeakDropTest` where ``[refine] peak_drop =
        "noisy"`` left it off (the look-back's ``drop_noise_*`` settings; both off when
        ``drop_noise_samples`` is 0; its held value: ``[refine] peak_hold``, ``peak_lead``; its detections
        confirmed by the fit's residual: ``peak_confirm``; the start: ``start_samples_noisy``). The local
        correction (``[lookback] mu_correct``) stops unless ``mu_correct_noisy``. Noise-free races never
        call this."""
        if self.drop is not None:
            self.drop.expect_noise()
        if not getattr(getattr(self.lookback, "settings", None), "mu_correct_noisy", False):
            self.correction = None
        self._add_peak_drop()
        rs = getattr(self.refiner, "settings", None)
        if self.peak_drop is not None:  # [refine] peak_noise_*, peak_hold, peak_lead, [lookback] drop_release
            s = self.lookback.settings
            self.peak_drop.expect_noise(getattr(rs, "peak_noise_k", s.drop_noise_k),
                                        getattr(rs, "peak_noise_h", s.drop_noise_h), int(s.drop_release),
                                        getattr(rs, "peak_hold", "fit"), float(getattr(rs, "peak_lead", 0.0)))
            if getattr(rs, "peak_confirm", False) and s.drop_residual_h > 0:  # [refine] peak_confirm
                self.peak_drop.confirm_with(ResidualCusum(s.drop_residual_k, s.drop_residual_h, s.drop_residual_load),
                                            rs.peak_confirm_level)
        if self._start_nominal:  # [refine] start_samples_noisy
            self._start_samples = int(getattr(rs, "start_samples_noisy", self._start_samples))
        self._peak_refit = self._peak_refit or getattr(rs, "peak_refit", "") == "noisy"
        self._peak_model = self._peak_model or getattr(rs, "peak_model", "") == "noisy"

    def _add_peak_drop(self) -> None:
        """The refined estimate's :class:`~llampc.adaptation.friction.PeakDropTest` (the look-back's
        ``drop_noise_*`` settings, no early release: :meth:`expect_noise` sets a noisy race's), where the
        refiner has ``peak_scale`` and ``drop_noise_samples`` > 0."""
        s = getattr(self.lookback, "settings", None)
        m = int(getattr(s, "drop_noise_samples", 0))
        if m > 0 and hasattr(self.refiner, "peak_scale") and self.peak_drop is None:
            self.peak_drop = PeakDropTest(m, s.drop_hold, s.drop_noise_k, s.drop_noise_h)

    def wait_ready(self, timeout: float | None = None) -> None:
        super().wait_ready(timeout)
        if self.correction is not None:
            self.correction.wait_jit(timeout)

    def reset(self, x0):
        super().reset(x0)
        self.lookback.reset()
        self.estimator.reset()
        if self.drop is not None:
            self.drop.reset()
        if self.peak_drop is not None:
            self.peak_drop.reset()
        if self.refiner is not None:
            self.refiner.reset()
        if self.correction is not None:
            self.correction.reset()
        self._pending = None
        self._trusted = False
        self._ready_run = 0
        self._theta_trusted = None
        self._x_prev = np.array(x0, float)
        self._u_last = None

    def adapt(self, obs, diag):
        t0 = time.perf_counter()
        x = np.asarray(obs.x, float)
        self._u_prev_obs = np.asarray(obs.u_prev, float)
        if self.refiner is not None:
            self._refine_pending()  # not done in a preparation phase: now, before the look-back moves on
        sampled = self._x_prev is not None
        sample = (self._x_prev, self._u_prev_obs, x)
        if sampled:
            best = self.lookback.update(self._x_prev, obs.u_prev, x)
            diag.sample_rejected = bool(self.lookback.last_rejected)
        else:  # the previous observation was rejected: no one-step sample, hold the selection
            best = self.lookback.best
            diag.sample_rejected = not bool(np.all(np.isfinite(x)))
        t1 = time.perf_counter()
        # a rejected observation breaks the chain: the next sample starts from the next good one
        # (pairing the older state with one step's input would be a wrong two-step sample)
        self._x_prev = None if diag.sample_rejected else x
        good = sample if sampled and not diag.sample_rejected else None
        if self.refiner is not None:
            out = self._adapt_refined(good, best, diag, t0, t1)
            if out is not None:
                return out
        if self.refiner is not None and self._start_nominal and not self._trusted:
            mu = mu_model = self.estimator.mu  # the start: the nominal friction too (mu0 until trusted)
            corrected = None
        else:
            mu, mu_model, corrected = self._bank_mu(good, best, diag)
        if best is None:
            theta, index = self.nominal_theta, -1
        elif self.refiner is not None and self._start_nominal and not self._trusted:
            theta, index = self.nominal_theta, int(best)  # the refiner's start: see the class docstring
        elif corrected is not None:
            theta, index = corrected, int(best)
        else:
            theta, index = self._bank_model(best), int(best)
        family = getattr(self.estimator, "model_theta", None)  # FamilyFrictionEstimator: its model
        if family is not None and best is not None:
            theta = family
        elif best is not None and self._model_estimate and self._trusted_or_bank():
            theta = self._with_friction(theta, mu_model)
        diag.timings["bank"] = t1 - t0
        diag.timings["window"] = time.perf_counter() - t1
        return theta, mu, index

    def _refine_pending(self) -> None:
        """The refiner's work on the last step's sample (in :meth:`prepare_next`, else before the next
        look-back update: the same operations in the same order either way)."""
        sample, self._pending = self._pending, None
        if sample is not None:
            self.refiner.observe(self.lookback, *sample)

    def _adapt_refined(self, sample, best, diag, t0: float, t1: float):
        """:meth:`adapt` with the refiner: the estimate it made from the samples before this step's
        (its work on this step's ``sample`` is done in the preparation phase, off the feedback path)."""
        self._pending = sample
        self._ready_run = self._ready_run + 1 if self.refiner.ready else 0
        if not self._trusted and self._ready_run < self._start_samples:
            return None  # the start or warming up: the bank's estimate (and model, or the nominal one)
        held = not self.refiner.ready  # after the start: [refine] untrusted = "hold" keeps the last trusted
        if held and (not self._hold_untrusted or self._theta_trusted is None):
            return None  # the bank's estimate and model
        self._trusted = True
        post = self.refiner.posterior
        ok = post is not None and bool(np.isfinite(post.mu) and np.all(np.isfinite(post.theta)))
        mu = self.estimator.update(post.mu if ok and not held else None)
        bank_drop = self._bank_drop and self.drop is not None
        if bank_drop:  # the bank's short window catches a sudden drop before the fit does
            mu = self.drop.update(self.lookback, self.estimator)
        if ok and self.peak_drop is not None:  # also while held: a drop is still caught
            seen = self.peak_drop.detections
            mu = self.peak_drop.update(self.refiner, post.mu, self.estimator)
            c = getattr(self.refiner, "last_peak_scale", None)
            if self._peak_refit and self.peak_drop.detections > seen and c is not None and c < 1.0:
                self.refiner.rescale_peaks(c)  # the fit (and the model) drop too
                post, held = self.refiner.posterior, False
        diag.mu_std = post.mu_std if ok else float("nan")
        diag.timings["bank"] = t1 - t0
        diag.timings["window"] = time.perf_counter() - t1
        if ok and not held:
            self._theta_trusted = post.theta
        theta = self._theta_trusted if held else (post.theta if ok else self.nominal_theta)
        if ((self._peak_model and self.peak_drop is not None and self.peak_drop.active)
                or (bank_drop and self.drop.active)):
            theta = self._scaled_to(theta, mu)
        return theta, mu, (-1 if best is None else int(best))

    def _bank_mu(self, sample, best, diag):
        """``(mu, mu_model, theta)``: this step's friction estimate from the bank (smoothed, with the local
        correction's factor, after the drop detector), the MPC model's friction (the same, or the smoothed
        one during a detection: :attr:`model_holds_detection`) and the corrected model (None without the
        correction)."""
        g = self._step_gamma()
        corrected, scale = self._corrected(sample, best)
        if g is None and scale is None:  # (the family estimator's update_from takes the look-back only)
            mu = self.estimator.update_from(self.lookback)
        else:
            mu = self.estimator.update_from(self.lookback, g, scale)
        diag.mu_std, mu_model = self.estimator.mu_std, mu
        if self.drop is not None:
            mu = self.drop.update(self.lookback, self.estimator)
            mu_model = mu if self.model_holds_detection else mu_model
        return mu, mu_model, corrected

    def _corrected(self, sample, best):
        """``(theta, scale)``: the bank's model (the mean of the ``model_top_k`` best) after the local
        correction on the samples up to this step's ``sample`` (stored first; None: rejected), and the
        factor it puts on the raw friction estimate; ``(None, None)`` when off, before a selection and for
        ``drop_hold + W`` steps after a detected drop (a window across a drop is fitted by a higher peak on a
        flatter tyre curve: the estimate would fall more slowly than the bank's)."""
        if self.correction is None:
            return None, None
        if sample is not None:
            self.correction.add(*sample)
        if best is None or self._after_drop():
            return None, None  # after a detected drop the window mixes two frictions: the bank's own
        theta = self.correction.correct(self._bank_model(best))
        return theta, math.exp(float(self.correction.factors[0]))

    def _bank_model(self, best: int) -> np.ndarray:
        """The bank's model for the MPC: the mean of the ``model_top_k`` best (:meth:`LookBack.mean_model`),
        or the selected model ``best`` itself for ``model_top_k = 1``."""
        return self.lookback.mean_model(self.model_top_k) if self.model_top_k > 1 else self.lookback.bank.theta[best]

    def _step_gamma(self) -> float | None:
        """This step's smoothing factor of the bank's estimate: ``[lookback] mu_gamma_drop`` for
        ``drop_hold + W`` steps after the detector's last detection, else ``mu_gamma``; None: the
        estimator's own ``gamma`` (both off, or the family estimate)."""
        if self._gamma_drop and self._after_drop():
            return self._gamma_drop
        return self._gamma_bank

    def _after_drop(self) -> bool:
        """Whether the drop detector's last detection is less than ``drop_hold + W`` steps ago."""
        return self.drop is not None and self.drop.since_detection < self._fast_steps

    def _trusted_or_bank(self) -> bool:
        """Whether the MPC's model is the bank's (not the refiner's nominal start model)."""
        return self.refiner is None or not self._start_nominal or self._trusted

    def _model_mu(self, theta) -> float:
        """The friction of the model ``theta`` (its peaks ``Df, Dr`` over the weight)."""
        return float(friction_coefficient(theta[4], theta[5], self.lookback.bank.consts[2]))

    def _with_friction(self, theta, mu: float, mu_theta: float | None = None):
        """``theta`` with ``Df, Dr`` scaled so that its friction is ``mu`` (``[lookback] model_friction =
        "estimate"``: the MPC predicts with the friction the planner plans with); ``mu_theta``: its own
        friction, if known."""
        mu_theta = self._model_mu(theta) if mu_theta is None else mu_theta
        if not (math.isfinite(mu) and mu > 0 and mu_theta > 0):
            return theta
        theta = np.array(theta, float)
        theta[[4, 5]] *= mu / mu_theta
        return theta

    def _scaled_to(self, theta, mu: float):
        """``theta`` with ``Df, Dr`` scaled down so that its friction is ``mu`` (``[refine] peak_model``:
        while a drop detection holds the planner's mu, the NMPC's model drops with it)."""
        mu_theta = self._model_mu(theta)
        return self._with_friction(theta, mu, mu_theta) if mu < mu_theta else theta
