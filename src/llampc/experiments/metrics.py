"""Race metrics of the paper (lap times, time off track, deviation from the race line, compute time)."""

from __future__ import annotations

import numpy as np


def lap_crossing_times(t, s, length: float, t0: float = 0.0, dt: float | None = None) -> list[float]:
    """Times at which the unwrapped progress ``s`` crosses ``length * k``, k = 1, 2, ...

    ``t (n,)`` are the step end times and ``s (n,)`` the unwrapped progress at them [m]; the crossing
    is interpolated linearly within the step (so lap times are not quantised to ``Ts``).
    """
    t, s = np.asarray(t, float), np.asarray(s, float)
    if t.size == 0:
        return []
    t_prev = np.concatenate([[t0 if dt is None else t[0] - dt], t[:-1]])
    s_prev = np.concatenate([[0.0], s[:-1]])
    out = []
    k = 1
    for i in range(t.size):
        while s[i] >= k * length:
            if s_prev[i] >= k * length or s[i] == s_prev[i]:
                out.append(float(t[i]))
            else:
                frac = (k * length - s_prev[i]) / (s[i] - s_prev[i])
                out.append(float(t_prev[i] + frac * (t[i] - t_prev[i])))
            k += 1
    return out


def lap_times(crossings: list[float], t0: float = 0.0) -> list[float]:
    """Lap durations from crossing times (lap 1 from the standing start at ``t0``)."""
    edges = [t0] + list(crossings)
    return [b - a for a, b in zip(edges[:-1], edges[1:], strict=True)]


def step_time_stats(step_time_s) -> dict:
    """``median``, ``p99``, ``max`` and ``mean`` of per-step compute times, in milliseconds."""
    a = np.asarray(step_time_s, float) * 1e3
    if a.size == 0:
        return {"median": None, "p99": None, "max": None, "mean": None}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "mean": float(a.mean())}


def summarize(trace: dict, length: float, dt: float, laps_target: int) -> dict:
    """The paper's metrics from a trace (dict of equal-length arrays, see the runner).

    Metrics cover the race until the target lap count is reached (or the race ended).
    """
    t, s = trace["t"], trace["s"]
    crossings = lap_crossing_times(t, s, length, dt=dt)
    laps = lap_times(crossings[:laps_target], t0=float(t[0] - dt) if len(t) else 0.0)
    off = ~np.asarray(trace["on_track"], bool)
    mu_err = np.abs(np.asarray(trace["mu_est"]) - np.asarray(trace["mu_true"]))
    cost = np.asarray(trace["mpc_cost"], float)
    return {
        "laps_completed": len(laps),
        "lap_times_s": laps,
        "race_time_s": float(sum(laps)) if laps else None,
        "violation_time_s": float(off.sum() * dt),
        "mean_deviation_m": float(np.nanmean(np.abs(trace["deviation"]))) if len(t) else None,
        "max_deviation_m": float(np.nanmax(np.abs(trace["deviation"]))) if len(t) else None,
        "step_time_ms": step_time_stats(trace["step_time_ms"] / 1e3),
        "mpc_cost_mean": float(np.nanmean(cost)) if np.isfinite(cost).any() else None,
        "mu_abs_error_mean": float(np.nanmean(mu_err)) if np.isfinite(mu_err).any() else None,
        "solver_failures": int(np.sum(~np.asarray(trace["mpc_success"], bool))),
        "rejected_samples": int(np.sum(np.asarray(trace.get("sample_rejected", [0]), bool))),
    }


def mu_error_after_change(trace: dict, settle_s: float = 2.0) -> float | None:
    """Mean ``|mu_est - mu_true|`` from ``settle_s`` seconds after the true friction first moves
    (None when it never moves or no finite estimate is left)."""
    t, mt, me = (np.asarray(trace[k], float) for k in ("t", "mu_true", "mu_est"))
    moved = np.flatnonzero(np.abs(mt - mt[0]) > 1e-12)
    if not moved.size:
        return None
    keep = (t >= t[moved[0]] + settle_s) & np.isfinite(me)
    return float(np.mean(np.abs(me[keep] - mt[keep]))) if keep.any() else None


def change_end(t: np.ndarray, mu_true: np.ndarray) -> float | None:
    """End of the friction change: the last step of a sudden drop (consecutive changes for less than
    1 s), or the onset of a gradual one; ``None`` if mu never changes."""
    ch = np.flatnonzero(np.abs(np.diff(mu_true)) > 0)
    if ch.size == 0:
        return None
    run = ch[: np.argmax(np.diff(np.append(ch, ch[-1] + 2)) > 1) + 1]
    if t[run[-1] + 1] - t[run[0]] < 1.0:
        return float(t[run[-1] + 1])
    return float(t[ch[0]])
