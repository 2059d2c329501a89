"""Lap counting by progress along the centre line."""

from __future__ import annotations

import math

import numpy as np

from .track import Track


class ProgressTracker:
    """Unwrapped arc length and completed laps of a car driving around ``track``.

    Each :meth:`update` projects the position with the previous arc length as hint and adds the
    wrapped change of ``s`` (in ``[-length/2, length/2)``), so crossing the start line forwards adds
    ``length`` to nothing but the unwrapped value, and small backward motion subtracts. The start line
    is ``s = 0``; the first position sets the unwrapped arc length to its ``s`` wrapped into
    ``[-length/2, length/2)`` (a car on the grid just behind the line starts slightly negative).
    ``lap`` is the number of completed laps, ``floor(s_unwrapped / length)``, never below 0.
    """

    __slots__ = ("track", "_s", "_s_unwrapped", "_max_lap")

    def __init__(self, track: Track):
        self.track = track
        self.reset()

    def reset(self) -> None:
        """Forget the history (the next update starts a new race)."""
        self._s = None
        self._s_unwrapped = 0.0
        self._max_lap = 0

    @property
    def s(self) -> float | None:
        """Arc length of the last position on the centre line [m], in ``[0, length)``."""
        return self._s

    @property
    def s_unwrapped(self) -> float:
        """Progress since the start line [m] (``length`` per lap)."""
        return self._s_unwrapped

    @property
    def lap(self) -> int:
        """Completed laps (by progress)."""
        return max(0, math.floor(self._s_unwrapped / self.track.length))

    def update(self, xy) -> tuple[float, int]:
        """Position ``xy (2,)`` [m] -> ``(s_unwrapped [m], lap)``."""
        xy = np.asarray(xy, dtype=float)
        length = self.track.length
        if self._s is None:
            s, _ = self.track.project(xy)
            s = float(s)
            self._s_unwrapped = (s + length / 2) % length - length / 2
        else:
            s, _ = self.track.project(xy, s_hint=self._s)
            s = float(s)
            self._s_unwrapped += (s - self._s + length / 2) % length - length / 2
        self._s = s
        return self._s_unwrapped, self.lap
