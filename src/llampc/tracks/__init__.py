"""Tracks: :class:`Track` (closed centre line, left/right widths, projection, inside test), CSV import
(ETHZ borders format and TUM/F1TENTH widths format), built-in procedural tracks, lap counting, and
the shared data folder of the paper's tracks (:func:`shared_dir`, ``$LLAMPC_SHARED``)."""

from .builtin import (
    DEFAULT_TRACK,
    TrackDesign,
    builtin_track,
    describe_track,
    list_tracks,
)
from .io import (
    PAPER_TRACKS,
    SHARED_ENV,
    load_track,
    read_track_csv,
    shared_dir,
    shared_file,
    write_track_csv,
)
from .progress import ProgressTracker
from .track import Track

__all__ = [
    "DEFAULT_TRACK", "PAPER_TRACKS", "SHARED_ENV", "ProgressTracker", "Track", "TrackDesign",
    "builtin_track", "describe_track", "list_tracks", "load_track", "read_track_csv", "shared_dir",
    "shared_file", "write_track_csv",
]
