"""Shared helpers of the adaptation tests."""

import numpy as np
import pytest


class ShortWindowLook:
    """A look-back stand-in whose short window says ``mu_recent``; the drop detector reads only this."""

    window, ready = 10, True

    def __init__(self):
        self.mu_recent = 1.0
        self.bank = type("B", (), {})()
        self.bank.mu = np.array([1.0])

    def recent_best_k(self, k, m):
        self.bank.mu = np.array([self.mu_recent])
        return np.zeros(1, np.int64)


@pytest.fixture
def short_look():
    """A fresh :class:`ShortWindowLook` (steady grip, mu 1)."""
    return ShortWindowLook()
