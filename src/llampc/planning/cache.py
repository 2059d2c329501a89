"""On-disk cache of planned tracks: race line + speed-profile library, keyed by all inputs.

The key is a SHA-256 of the track arrays (centre, widths, borders), the vehicle parameters, the
input limits, the planning settings, the package version and :data:`CACHE_FORMAT`, so any change
of an input plans afresh. Entries are ``.npz`` files under ``$LLAMPC_CACHE_DIR`` (default
``~/.cache/llampc``) in ``planning/``, written atomically (temporary file in the same folder, then
``os.replace``); an entry that cannot be read or does not match its key is ignored and rebuilt.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..fileio import atomic_write
from ..settings import setting, to_dict, validate
from ..vehicle import ORCA, ORCA_LIMITS, InputLimits, VehicleParams
from .raceline import (
    RaceLine,
    RaceLineSettings,
    min_curvature_line,
    resolve_settings,
    track_scale,
)
from .speed_profile import SpeedProfileLibrary, SpeedProfileSettings, build_library

CACHE_FORMAT = 1
"""Version of the cache-entry layout (bump to invalidate old entries)."""


@dataclass(frozen=True)
class PlanningSettings:
    """Settings of :func:`plan_track`: the race line and the speed-profile library."""

    raceline: RaceLineSettings = setting(RaceLineSettings(), "race-line settings")
    speed: SpeedProfileSettings = setting(SpeedProfileSettings(), "speed-profile settings")

    def __post_init__(self):
        validate(self)


def cache_dir() -> Path:
    """``$LLAMPC_CACHE_DIR`` or ``~/.cache/llampc`` (not created here)."""
    env = os.environ.get("LLAMPC_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "llampc"


def feed_digest(h, obj):
    """Feed ``obj`` into the hash ``h``: arrays (or lists of arrays) by shape and float64 bytes,
    anything else as sorted JSON; a separator after each. The cache keys are built from it."""
    if isinstance(obj, np.ndarray) or isinstance(obj, (list, tuple)) and obj and isinstance(obj[0], np.ndarray):
        for a in (obj if isinstance(obj, (list, tuple)) else [obj]):
            a = np.ascontiguousarray(np.asarray(a, dtype=float))
            h.update(repr(a.shape).encode())
            h.update(a.tobytes())
    else:
        h.update(json.dumps(obj, sort_keys=True, default=repr).encode())
    h.update(b"|")


def cache_key(centre, w_left, w_right, borders, params: VehicleParams, limits: InputLimits,
              settings: PlanningSettings) -> str:
    """Hex SHA-256 of every input of the planning (see the module docstring)."""
    h = hashlib.sha256()
    feed_digest(h, {"format": CACHE_FORMAT, "version": __version__})
    feed_digest(h, [np.asarray(centre), np.asarray(w_left), np.asarray(w_right)])
    feed_digest(h, [np.asarray(b) for b in borders] if borders is not None else "no-borders")
    feed_digest(h, {f.name: np.asarray(getattr(params, f.name)).tolist() for f in dataclasses.fields(params)})
    feed_digest(h, dataclasses.asdict(limits))
    feed_digest(h, to_dict(settings))
    return h.hexdigest()


_RL_FIELDS = ("xy", "s", "psi", "kappa", "offset")
_LIB_FIELDS = ("mus", "v", "v_corner")


def _save(path: Path, key: str, raceline: RaceLine, library: SpeedProfileLibrary) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"rl_{k}": getattr(raceline, k) for k in _RL_FIELDS}
    arrays.update({f"lib_{k}": getattr(library, k) for k in _LIB_FIELDS})
    atomic_write(path, lambda f: np.savez(f, key=np.array(key), rl_length=np.array(raceline.length), **arrays))


def _load(path: Path, key: str):
    """The cached pair, or None when the entry is missing, unreadable or for another key."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            length = float(z["rl_length"])
            rl = RaceLine(length=length, **{k: z[f"rl_{k}"] for k in _RL_FIELDS})
            lib = SpeedProfileLibrary(s=rl.s, length=length, **{k: z[f"lib_{k}"] for k in _LIB_FIELDS})
        if not (np.all(np.isfinite(lib.v)) and np.all(lib.v > 0)):
            return None
        return rl, lib
    except FileNotFoundError:
        return None
    except Exception:  # corrupt / truncated / foreign file: rebuild
        return None


def plan_arrays(centre, w_left, w_right, borders=None, settings: PlanningSettings | None = None,
                params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                use_cache: bool = True, progress: bool = False) -> tuple[RaceLine, SpeedProfileLibrary]:
    """Race line and speed-profile library of a track given as arrays (see :func:`plan_track`).
    ``progress``: when the plan is not in the cache, report its two stages on stderr."""
    from ..progress import progress as reporter

    settings = settings or PlanningSettings()
    # the key holds the resolved values: "auto" and the same explicit numbers share an entry
    rls = resolve_settings(settings.raceline, centre, w_left, w_right)
    settings = dataclasses.replace(settings, raceline=rls)
    key = cache_key(centre, w_left, w_right, borders, params, limits, settings)
    path = cache_dir() / "planning" / f"{key[:32]}.npz"
    if use_cache:
        hit = _load(path, key)
        if hit is not None:
            return hit
    nodes = max(8, round(_loop_length(centre) / rls.step))
    desc = (f"planning race line (~{nodes} nodes, track scale {track_scale(centre, w_left, w_right):g}) "
            "and speed profiles (not in the cache)")
    with reporter(2, desc, unit="stages", enabled=progress) as bar:
        rl = min_curvature_line(centre, w_left, w_right, settings=settings.raceline, borders=borders)
        bar.update(1)
        lib = build_library(rl, params, limits, settings=settings.speed)
        bar.update(1)
    if use_cache:
        try:
            _save(path, key, rl, lib)
        except OSError:  # a read-only or full cache folder must not stop a race
            pass
    return rl, lib


def _loop_length(centre) -> float:
    """Length [m] of the closed polygon through ``centre (M, 2)``."""
    c = np.asarray(centre, float)
    return float(np.sum(np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)))


def plan_track(track, settings: PlanningSettings | None = None, params: VehicleParams = ORCA,
               limits: InputLimits = ORCA_LIMITS, use_cache: bool = True, progress: bool = False
               ) -> tuple[RaceLine, SpeedProfileLibrary]:
    """Race line and per-mu speed library of a :class:`~llampc.tracks.Track` (or any object with
    ``centre``, ``w_left``, ``w_right`` and optionally ``border_polylines()``), from the on-disk
    cache when an entry for exactly these inputs exists (repeated runs start instantly)."""
    borders = track.border_polylines() if hasattr(track, "border_polylines") else None
    return plan_arrays(track.centre, track.w_left, track.w_right, borders, settings, params, limits,
                       use_cache, progress)


__all__ = ["CACHE_FORMAT", "PlanningSettings", "cache_dir", "cache_key", "plan_arrays", "plan_track"]
