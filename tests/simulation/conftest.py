"""A tiny analytic circular track obeying the ``llampc.tracks.Track`` contract (for plant tests
that must not depend on the track module)."""

import numpy as np
import pytest


class CircleTrack:
    """Counter-clockwise circle of radius ``R`` around the origin, start at ``(R, 0)`` heading +y."""

    def __init__(self, R=2.0, width=0.4, M=400, name="circle"):
        self.name, self.R, self.half = name, float(R), width / 2
        self.length = 2 * np.pi * self.R
        self.s = np.linspace(0, self.length, M, endpoint=False)
        a = self.s / self.R
        self.centre = self.R * np.column_stack([np.cos(a), np.sin(a)])
        self.w_left = np.full(M, self.half)
        self.w_right = np.full(M, self.half)

    def interpolate(self, s):
        a = np.mod(np.asarray(s, float), self.length) / self.R
        xy = self.R * np.stack([np.cos(a), np.sin(a)], axis=-1)
        heading = np.arctan2(np.cos(a), -np.sin(a))
        w = np.full(np.shape(a), self.half)
        return xy, heading, w, w

    def normal(self, s):
        a = np.mod(np.asarray(s, float), self.length) / self.R
        return -np.stack([np.cos(a), np.sin(a)], axis=-1)

    def project(self, xy, s_hint=None):
        xy = np.asarray(xy, float)
        a = np.mod(np.arctan2(xy[..., 1], xy[..., 0]), 2 * np.pi)
        return a * self.R, self.R - np.hypot(xy[..., 0], xy[..., 1])

    def is_inside(self, xy, half_width=0.0):
        _, n = self.project(xy)
        return np.abs(n) + half_width <= self.half


@pytest.fixture
def circle():
    return CircleTrack()
