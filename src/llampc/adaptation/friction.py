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
from ..settings import check_value, integer

DEFAULT_GAMMA = 0.3
"""Smoothing factor chosen by ``benchmarks/study_lookback.py`` (a time constant of about 3 steps):
smaller errors than no smoothing, a faster response than gamma = 0.1 (figures: benchmarks/README.md).
``K = 1`` stays the estimator's default as in the paper; averaging the ``K`` best models reduces the
error further."""


class FrictionEstimator:
    """Exponentially smoothed friction coefficient of the selected model(s).

    Parameters
    ----------
    gamma : smoothing factor in ``(0, 1]`` (1: no smoothing).
    mu0 : estimate before the first selection (the paper starts at 1.0).
    K : number of best models averaged for ``mu_bar`` (used by :meth:`update_from`).
    """

    def __init__(self, gamma: float = DEFAULT_GAMMA, mu0: float = 1.0, K: int = 1):
        if not (isinstance(gamma, (int, float)) and 0.0 < gamma <= 1.0):
            raise LlampcInputError(f"FrictionEstimator gamma must be in (0, 1], got {gamma!r}")
        if not (isinstance(mu0, (int, float)) and math.isfinite(mu0) and mu0 > 0):
            raise LlampcInputError(f"FrictionEstimator mu0 must be finite and > 0, got {mu0!r}")
        check_value("FrictionEstimator K", K, integer(1))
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
        self.mu_std = float("nan")
        """Standard deviation of ``mu`` over the ``K`` best models at the last :meth:`update_from` (0 for
        ``K = 1``; NaN before the first selection)."""

    def update(self, mu_bar: float | None) -> float:
        """One smoothing step with the raw estimate ``mu_bar`` (None, NaN: no selection, keep ``mu``)."""
        if mu_bar is None or not math.isfinite(mu_bar):
            return self.mu
        self.mu_bar = float(mu_bar)
        self.mu = self.gamma * self.mu_bar + (1.0 - self.gamma) * self.mu
        return self.mu

    def update_from(self, lookback) -> float:
        """One step from a :class:`~llampc.adaptation.LookBack`: mean ``mu`` of its ``K`` best models."""
        self.mu_std = float("nan")
        if not lookback.ready:
            return self.update(None)
        if self.K == 1:  # the mean of one value is that value
            best = lookback.best
            self.mu_std = float("nan") if best is None else 0.0
            return self.update(None if best is None else float(lookback.bank.mu[best]))
        idx = lookback.best_k(self.K)
        if idx.size == 0:
            return self.update(None)
        mu = lookback.bank.mu.take(idx)
        mean = float(np.add.reduce(mu) / mu.size)  # np.mean's arithmetic: pairwise sum, one division
        self.mu_std = float(np.sqrt(np.add.reduce((mu - mean) ** 2) / mu.size))
        return self.update(mean)
