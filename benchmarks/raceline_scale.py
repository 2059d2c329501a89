"""Minimum-curvature race line at any scale: default settings on full-size circuits.

Per circuit (the six TUM circuits of ``shared/tracks/tum`` and unseen synthetic full-size ones):
the track scale sigma, the node count, the race line's planning time with default settings
(cold, no cache) and its curvature integral, against TUM's published line, the centre line's and,
on every circuit, a fine run (2 m nodes, pure minimum curvature: length weight 0, 2 m trust
region). All curvature integrals are ``RaceLine.from_points(xy, step=2.0).curvature_cost``; the
clearance is TUM's 0.62 m (``--margin``). The last rows plan the 1:43 tracks with defaults.

    python benchmarks/raceline_scale.py [--margin 0.62] [--no-fine] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from llampc.planning import (
    RaceLine,
    RaceLineSettings,
    min_curvature_line,
    resolve_settings,
    track_scale,
)
from llampc.tracks import Track, list_tracks, load_track, shared_dir

TUM = ("BrandsHatch", "Catalunya", "Monza", "Norisring", "Silverstone", "Spielberg")
EVAL_STEP = 2.0
FINE = RaceLineSettings(step=2.0, trust=2.0, length_weight=0.0, homotopy=())


def generated_circuit(length_m: float = 5000.0, width_m: float = 12.0, seed: int = 3) -> Track:
    """A closed circuit (radius a sum of random harmonics 2-10, hairpins down to ~9 m radius) of
    ``length_m`` and constant ``width_m``, never seen while the defaults were chosen."""
    rng = np.random.default_rng(seed)
    th = np.linspace(0.0, 2 * np.pi, 1000, endpoint=False)
    r = np.ones_like(th)
    for k in range(2, 11):
        r += rng.uniform(0.3, 1.0) * 0.7 / k * np.cos(k * th + rng.uniform(0, 2 * np.pi))
    xy = np.column_stack([r * np.cos(th), r * np.sin(th)])
    xy *= length_m / np.sum(np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1))
    w = np.full(len(xy), width_m / 2)
    return Track.from_widths(xy, w, w, f"generated-{seed}")


def scaled(track: Track, factor: float) -> Track:
    """``track`` with every length multiplied by ``factor``."""
    return Track(track.centre * factor, np.asarray(track.w_left) * factor,
                 np.asarray(track.w_right) * factor, f"{track.name}x{factor:g}")


def curvature(xy) -> float:
    return RaceLine.from_points(xy, step=EVAL_STEP).curvature_cost


def plan(track: Track, margin: float, settings: RaceLineSettings | None = None):
    """``(line, seconds)`` of the race line of ``track`` (process-independent wall time)."""
    t0 = time.perf_counter()
    line = min_curvature_line(track.centre, track.w_left, track.w_right, margin=margin,
                              settings=settings, borders=track.border_polylines())
    return line, time.perf_counter() - t0


def circuits(root, only):
    """``[(track, TUM's line or None), ...]``: the TUM circuits found, then the unseen ones."""
    out = []
    tum = None if root is None else root / "tracks" / "tum"
    for name in TUM:
        if tum is not None and (tum / f"{name}.csv").is_file():
            ref = np.loadtxt(tum / "racelines" / f"{name}.csv", delimiter=",", comments="#")
            out.append((load_track(tum / f"{name}.csv"), ref))
    ethz = None if root is None else root / "tracks" / "ethz.csv"
    if ethz is not None and ethz.is_file():
        out.append((scaled(load_track(ethz), 43.0), None))
    out += [(generated_circuit(5000.0, 12.0, 3), None), (generated_circuit(3500.0, 10.0, 5), None)]
    return [(t, r) for t, r in out if not only or t.name in only]


def row(track: Track, ref, margin: float, fine: bool) -> str:
    st = resolve_settings(RaceLineSettings(margin=margin), track.centre, track.w_left, track.w_right)
    line, dt = plan(track, margin)
    ours = curvature(line.xy)
    tum = f"{curvature(ref):.4f}" if ref is not None else "-"
    fine_txt = f"{curvature(plan(track, margin, FINE)[0].xy):.4f}" if fine else "-"
    ratio = f"{ours / curvature(ref):.3f}" if ref is not None else "-"
    return (f"| {track.name} | {track.length / 1000:.2f} | {track_scale(track.centre, track.w_left, track.w_right):g} "
            f"| {len(line.s)} ({st.step:.2f} m) | {dt:.1f} | {ours:.4f} | {tum} | {ratio} | {fine_txt} "
            f"| {curvature(track.centre):.4f} |")


def small_rows():
    """The 1:43 tracks with defaults: node count, time, curvature integral (their own units)."""
    for name in list(list_tracks()) + ["ethz", "ethzmobil"]:
        try:
            track = load_track(name)
        except Exception:  # the paper tracks need shared/
            continue
        line, dt = plan(track, 0.04)
        print(f"| {name} (1:43) | {track.length:.1f} m | 1 | {len(line.s)} | {dt:.2f} "
              f"| {line.curvature_cost:.3f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--margin", type=float, default=0.62, help="clearance [m] (TUM's: 0.62)")
    ap.add_argument("--no-fine", action="store_true", help="skip the fine 2 m reference runs")
    ap.add_argument("--only", nargs="*", default=(), help="circuit names to run")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; clearance {args.margin} m")
    print("| circuit | km | sigma | nodes (step) | plan s | ours | TUM | ours/TUM | fine 2 m | centre |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for track, ref in circuits(shared_dir(), set(args.only)):
        print(row(track, ref, args.margin, not args.no_fine), flush=True)
    if not args.only:
        print("\n| 1:43 track | length | sigma | nodes | plan s | curvature integral [1/m] |")
        print("|---|---|---|---|---|---|")
        small_rows()
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
