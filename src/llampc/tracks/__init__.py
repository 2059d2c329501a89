"""Tracks: :class:`Track` (closed centre line, left/right widths, projection, inside test), CSV import
(ETHZ borders format and TUM/F1TENTH widths format), built-in procedural tracks, lap counting."""

from .builtin import DEFAULT_TRACK, TrackDesign, builtin_track, describe_track, list_tracks
from .io import load_track, read_track_csv, write_track_csv
from .progress import ProgressTracker
from .track import Track

__all__ = [
    "DEFAULT_TRACK", "ProgressTracker", "Track", "TrackDesign", "builtin_track", "describe_track",
    "list_tracks", "load_track", "read_track_csv", "write_track_csv",
]
