"""The high-fidelity suite of ``llampc reproduce --suite high-fidelity`` (issue 16): the Oracle,
LLA-MPC and the nominal MPC on full-size TUM circuits, on the CommonRoad multibody plant, scenario
``linear-decay`` (:func:`llampc.experiments.highfidelity.race_settings`).

It runs on the paper suite's machinery (:mod:`llampc.experiments.sweep`: the grid of
:class:`~llampc.experiments.sweep.RunSpec`, resume, workers, Ray, atomic writes) and writes under
``OUT/high-fidelity/``::

    runs/<run_id>/summary.json    # written last: the run is finished
    runs/<run_id>/metrics.json    # the mu error from 2 s after the friction change, the run's wall time
    runs/<run_id>/trace.csv       # slim: every TRACE_EVERY-th step, a few columns, rounded
    runs/<run_id>/mu.png, trajectory.png
    results.csv, table.md, figures/, manifest.json

and its section of ``OUT/report.html`` (:func:`llampc.experiments.report.update_highfidelity_section`).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import LlampcInputError
from .highfidelity import LLA_BANK_SIZE
from .sweep import ControllerSpec, RunSpec, lla_key, run_dir

SUITE = "high-fidelity"
"""The suite's name (``--suite``), its output sub-folder of ``OUT`` and the group of its runs."""
DEFAULT_TRACKS = ("Norisring", "Spielberg")
"""The circuits of the suite by default (TUM's ``Norisring.csv``, ``Spielberg.csv``)."""
DEFAULT_RUNS = 2
"""Seeds per circuit and controller by default (0..K-1)."""
DEFAULT_LAPS = 3
DEFAULT_BANK_SIZE = LLA_BANK_SIZE
SCENARIO = "linear-decay"
TRACE_EVERY = 10
"""A run folder's ``trace.csv`` keeps every 10th step (0.2 s): enough for the suite's figures."""
TRACE_KEEP = {"t": 2, "x": 2, "y": 2, "vx": 3, "vy": 3, "mu_true": 4, "mu_est": 4, "on_track": None,
              "lap": None, "s": 2}
"""Columns of the slim trace and their decimals (None: as they are)."""
RUN_FIGURES = ("mu.png", "trajectory.png")
CONTROLLER_COLOURS = {"oracle": "goldenrod", "nominal": "tab:red"}


class SuiteError(LlampcInputError):
    """The high-fidelity suite cannot start: no optional extra, no TUM circuits, bad option."""


# -- the grid ----------------------------------------------------------------------------------------
def require_extra() -> None:
    """Refuse (one line) to race without the optional extra ``commonroad-vehicle-models``."""
    try:
        import vehiclemodels  # noqa: F401
    except ImportError:
        raise SuiteError("--suite high-fidelity needs the optional package commonroad-vehicle-models: "
                         "pip install 'llampc[highfidelity]'") from None


def circuits_dir(tracks_dir: Path | None = None) -> Path:
    """``tracks_dir``, else the shared data folder's ``tracks/tum/`` (a :class:`SuiteError` when absent)."""
    from ..tracks import shared_dir

    if tracks_dir is not None:
        d = Path(tracks_dir)
        if not d.is_dir():
            raise SuiteError(f"--tracks-dir {tracks_dir}: not a folder")
        return d
    shared = shared_dir()
    d = None if shared is None else shared / "tracks" / "tum"
    if d is None or not d.is_dir():
        where = d if d is not None else "no shared data folder (LLAMPC_SHARED is not set)"
        raise SuiteError(f"--suite high-fidelity needs the TUM circuits: {where} not found "
                         f"(pass --tracks-dir DIR, a folder of circuit CSV files such as Norisring.csv)")
    return d


def resolve_circuits(names: Sequence[str], tracks_dir: Path | None = None) -> dict[str, str]:
    """``{circuit name: CSV path}`` for ``names`` (a name of a CSV in :func:`circuits_dir`, or a path)."""
    out = {}
    for name in names:
        p = Path(name)
        if name.endswith(".csv") or "/" in name:
            if not p.is_file():
                raise SuiteError(f"--tracks {name}: file not found")
            out[p.stem] = str(p.resolve())
            continue
        d = circuits_dir(tracks_dir)
        if not (d / f"{name}.csv").is_file():
            known = sorted(f.stem for f in d.glob("*.csv"))
            raise SuiteError(f"circuit {name!r}: {name}.csv not found in {d}; there: {', '.join(known) or 'none'}")
        out[name] = str((d / f"{name}.csv").resolve())
    if not out:
        raise SuiteError("--tracks: no circuit given")
    return out


def suite_controllers(bank_size: int = DEFAULT_BANK_SIZE) -> tuple[ControllerSpec, ...]:
    """The suite's columns: the Oracle, LLA-MPC with a bank of ``bank_size`` models, the nominal MPC."""
    return (ControllerSpec("oracle", "oracle", None, "Oracle"),
            ControllerSpec(lla_key(bank_size), "lla", int(bank_size), f"LLA-MPC N={bank_size}"),
            ControllerSpec("nominal", "nominal", None, "Nominal MPC"))


ALWAYS_KEPT = ("track", "controller", "scenario", "laps", "seed")
"""The fields a run's settings name even at their defaults (as the paper grid's runs do)."""


def _non_default(settings) -> dict:
    """The fields of a ``RaceSettings`` that differ from the defaults, and :data:`ALWAYS_KEPT`."""
    defaults = {f.name: f.default for f in dataclasses.fields(settings)}
    return {k: v for k, v in dataclasses.asdict(settings).items() if k in ALWAYS_KEPT or v != defaults[k]}


def seed_reaches(settings: dict) -> bool:
    """Whether a race's seed changes it: it seeds only the bank's sampling (LLA-MPC), APACRace's
    network and the observation noise (``RaceSettings.seed``); the Oracle and the nominal MPC without
    noise draw nothing."""
    return settings.get("controller") in ("lla", "apacrace") or settings.get("state_noise") is not None


def suite_grid(circuits: dict[str, str], seeds: Iterable[int] = range(DEFAULT_RUNS), *,
               laps: int = DEFAULT_LAPS, bank_size: int = DEFAULT_BANK_SIZE,
               overrides: dict | None = None) -> list[RunSpec]:
    """circuits x controllers x seeds, each race from :func:`~llampc.experiments.highfidelity.race_settings`
    (``overrides``: further ``RaceSettings`` fields, e.g. ``max_time``). A race its seed does not reach
    (see :func:`seed_reaches`) runs for the first seed only: the others would repeat it."""
    from .highfidelity import race_settings

    seeds = [int(s) for s in seeds]
    grid = []
    for name, path in circuits.items():
        for c in suite_controllers(bank_size):
            for seed in seeds:
                settings = _non_default(race_settings(path, c.controller, seed, int(laps), int(bank_size),
                                                      **(overrides or {})))
                if seed != seeds[0] and not seed_reaches(settings):
                    continue
                if c.controller != "lla":
                    settings.pop("bank_size", None)
                    settings.pop("window", None)
                grid.append(RunSpec(name, SCENARIO, c.key, seed, settings, {}, SUITE))
    return grid


# -- one race ------------------------------------------------------------------------------------------
@dataclass
class SlimResult:
    """What :func:`~llampc.experiments.sweep.execute_run` writes of a suite race."""

    summary: dict
    trace: dict


def slim_trace(trace: dict, every: int = TRACE_EVERY) -> dict:
    """Every ``every``-th row of ``trace`` (and its last), the columns of :data:`TRACE_KEEP`, rounded."""
    n = len(trace["t"])
    idx = np.unique(np.r_[np.arange(0, n, every), n - 1]) if n else np.zeros(0, int)
    out = {}
    for k, digits in TRACE_KEEP.items():
        col = np.asarray(trace[k])[idx]
        out[k] = col if digits is None else np.round(col.astype(float), digits)
    return out


def _save_figure(fig, path: Path) -> None:
    from ..fileio import atomic_write_bytes
    from .plots import pyplot

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    finally:
        pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())


def suite_run(spec: RunSpec, out: str, race_fn=None) -> SlimResult:
    """Race ``spec`` (``race_fn``, default the real race) and write its ``metrics.json`` and figures
    into its run folder under ``out``; ``summary.json`` and the slim trace are written by the sweep."""
    import time

    from .metrics import mu_error_after_change
    from .outputs import write_json
    from .plots import mu_figure, trajectory_figure
    from .sweep import race_run_fn

    t0 = time.perf_counter()
    result = (race_fn or race_run_fn)(spec)
    d = run_dir(out, spec)
    d.mkdir(parents=True, exist_ok=True)
    if len(result.trace["t"]) > 1:
        _save_figure(mu_figure(result.trace), d / "mu.png")
        _save_figure(trajectory_figure(result), d / "trajectory.png")
    write_json(d / "metrics.json", {"mu_err_after_2s": mu_error_after_change(result.trace),
                                    "run_wall_s": time.perf_counter() - t0})
    summary = dict(result.summary, trace_every=TRACE_EVERY)
    return SlimResult(summary, slim_trace(result.trace))


def run_fn(out) -> functools.partial:
    """The sweep's ``run_fn`` for the suite (picklable, for workers and Ray): :func:`suite_run`."""
    return functools.partial(suite_run, out=str(Path(out).resolve()))


# -- tables --------------------------------------------------------------------------------------------
def _metrics(path: Path | None) -> dict:
    import json

    p = None if path is None else path / "metrics.json"
    return json.loads(p.read_text()) if p is not None and p.is_file() else {}


def run_row(record) -> dict:
    """One row of ``results.csv`` / the per-run table: a finished, failed or missing run."""
    s, spec = record.summary or {}, record.spec
    m = _metrics(record.path) if record.status == "done" else {}
    st = s.get("step_time_ms") or {}
    return {"track": spec.track, "controller": spec.controller_key, "seed": spec.seed, "status": record.status,
            "end": s.get("end_reason", record.error or ""),
            "laps": " ".join(f"{x:.2f}" for x in s.get("lap_times_s") or []),
            "race_s": s.get("race_time_s"), "off_track_s": s.get("violation_time_s"),
            "mean_dev_m": s.get("mean_deviation_m"), "step_ms_median": st.get("median"),
            "step_ms_p99": st.get("p99"), "mu_err_after_2s": m.get("mu_err_after_2s"),
            "wall_s": s.get("wall_time_s"), "run_wall_s": m.get("run_wall_s"), "run_id": spec.run_id}


def _mean(values) -> float | None:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else None


def circuit_rows(records) -> list[dict]:
    """Per circuit and controller (over seeds): finished runs, the mean of each lap time (of the runs
    that drove that lap), off track, deviation, the median of the step-time medians, the largest p99,
    the mean mu error from 2 s after the change and the mean wall time per race."""
    groups: dict[tuple, list] = {}
    for r in records:
        groups.setdefault((r.spec.track, r.spec.controller_key), []).append(r)
    rows = []
    for (track, key), recs in groups.items():
        done = [r for r in recs if r.status == "done"]
        sums = [r.summary for r in done]
        laps_target = max([int(s.get("laps_target") or 0) for s in sums]
                          + [int(r.spec.settings.get("laps", DEFAULT_LAPS)) for r in recs])
        finished = sum(len(s.get("lap_times_s") or []) >= laps_target for s in sums)
        row = {"track": track, "controller": key, "finished": f"{finished}/{len(recs)}"}
        for k in range(laps_target):
            row[f"lap{k + 1}_s"] = _mean(s["lap_times_s"][k] for s in sums if len(s.get("lap_times_s") or []) > k)
        st = [s.get("step_time_ms") or {} for s in sums]
        meds = [x.get("median") for x in st if x.get("median") is not None]
        p99 = [x.get("p99") for x in st if x.get("p99") is not None]
        row.update(off_track_s=_mean(s.get("violation_time_s") for s in sums),
                   mean_dev_m=_mean(s.get("mean_deviation_m") for s in sums),
                   step_ms_median=float(np.median(meds)) if meds else None,
                   step_ms_p99_max=max(p99) if p99 else None,
                   mu_err_after_2s=_mean(_metrics(r.path).get("mu_err_after_2s") for r in done),
                   wall_s=_mean(s.get("wall_time_s") for s in sums))
        rows.append(row)
    return rows


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def markdown_table(rows: Sequence[dict]) -> list[str]:
    """``rows`` (dicts of equal keys) as the lines of a Markdown table."""
    if not rows:
        return ["(no runs)"]
    cols = list(dict.fromkeys(k for r in rows for k in r))
    return (["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            + ["| " + " | ".join(_fmt(r.get(c)).replace("|", "/") for c in cols) + " |" for r in rows])


def table_markdown(circuits: Sequence[dict], runs: Sequence[dict]) -> str:
    """``table.md``: the per-circuit table, then one row per run (the end reason's kind only)."""
    short = [dict({k: v for k, v in r.items() if k not in ("run_id", "status")},
                  end=str(r["end"]).split(":")[0]) for r in runs]
    return "\n".join(["# High-fidelity suite", "",
                      f"Scenario {SCENARIO}, CommonRoad multibody plant. Per circuit and controller (means over "
                      "the seeds; lap K over the runs that drove it; step time: median of the runs' medians, "
                      "largest p99; mu error: mean |mu_est - mu_true| from 2 s after the friction change; "
                      "wall_s: the race loop's wall time).", "",
                      *markdown_table(circuits), "", "## Runs", "",
                      "Full end reasons in results.csv.", "", *markdown_table(short)]) + "\n"


# -- figures -------------------------------------------------------------------------------------------
def _first_per_controller(records, track: str) -> list:
    out = {}
    for r in sorted((r for r in records if r.spec.track == track and r.status == "done"), key=lambda r: r.spec.seed):
        out.setdefault(r.spec.controller_key, r)
    return list(out.values())


def fig_mu(records, fig_dir: Path, track: str) -> Path | None:
    """Every controller's estimate (first finished seed) on ``track`` over its own run's plant friction
    (wide, light line of the same colour: ``linear-decay`` starts at the end of that run's lap 1)."""
    from .plots import pyplot

    runs = [(r, tr) for r in _first_per_controller(records, track) for tr in [r.trace()]
            if tr is not None and len(tr.get("t", [])) > 1]
    if not runs:
        return None
    fig, ax = pyplot().subplots(figsize=(7.5, 3.2))
    for r, tr in runs:  # the change follows the distance driven, so each run has its own plant curve
        colour = CONTROLLER_COLOURS.get(r.spec.controller_key, "tab:blue")
        ax.plot(tr["t"], tr["mu_true"], color=colour, lw=2.4, alpha=0.35)
        ax.plot(tr["t"], tr["mu_est"], lw=1.0, color=colour, ls="--" if r.spec.controller_key == "oracle" else "-",
                label=f"{r.spec.controller_key} (seed {r.spec.seed}, {r.summary.get('end_reason', '').split(':')[0]})")
    ax.plot([], [], color="0.5", lw=2.4, alpha=0.35, label="plant (wide, light: per run)")
    ax.set(xlabel="t [s]", ylabel="mu", title=f"{track}: friction estimate against the plant's ({SCENARIO})")
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    p = fig_dir / f"mu_{track}.png"
    _save_figure(fig, p)
    return p


def _race_line(track):
    """The full-size car's race line of ``track`` (from the plan cache), or None when it cannot be had
    (it is decoration, and the start arrow's reference)."""
    try:
        from ..vehicle.presets import get_preset
        from .highfidelity import plan_fullsize

        return plan_fullsize(track, get_preset("fullsize"))[0]
    except Exception:  # noqa: BLE001 - the figure is drawn without it
        return None


def fig_trajectories(records, fig_dir: Path, track: str) -> Path | None:
    """One panel per controller (first finished seed): the path coloured by speed on the circuit map."""
    from ..tracks import load_track
    from .plots import pyplot, trajectory_plot

    runs = [(r, tr) for r in _first_per_controller(records, track) for tr in [r.trace()]
            if tr is not None and len(tr.get("t", [])) > 1]
    if not runs:
        return None
    trk = load_track(runs[0][0].spec.settings["track"])
    line = _race_line(trk)
    c = trk.centre
    aspect = float(np.ptp(c[:, 1]) + 30.0) / float(np.ptp(c[:, 0]) + 30.0)
    fig, axes = pyplot().subplots(1, len(runs), figsize=(4.8 * len(runs) + 1.0, 4.8 * aspect + 0.9),
                                  squeeze=False, constrained_layout=True)
    vmax = max(float(np.nanmax(np.hypot(tr["vx"], tr["vy"]))) for _, tr in runs)
    lc = None
    for ax, (r, tr) in zip(axes[0], runs, strict=True):
        laps = ", ".join(f"{v:.2f}" for v in (r.summary.get("lap_times_s") or []))
        lc = trajectory_plot(ax, trk, line, tr, f"{r.spec.controller_key} (seed {r.spec.seed}) laps [{laps}] s")
        lc.set_clim(0.0, vmax)
        ax.title.set_fontsize(8)
    fig.suptitle(f"{track}: {SCENARIO}, path coloured by speed", fontsize=10)
    fig.colorbar(lc, ax=axes.ravel().tolist(), label="speed [m/s]", shrink=0.9)
    p = fig_dir / f"trajectories_{track}.png"
    _save_figure(fig, p)
    return p


# -- the suite's report --------------------------------------------------------------------------------
@dataclass
class SuitePaths:
    folder: Path
    results_csv: Path
    table_md: Path
    manifest_json: Path
    report_html: Path
    figures: list


def suite_folder(out) -> Path:
    """``OUT/high-fidelity``: where the suite's runs and tables go."""
    return Path(out) / SUITE


def write_suite_report(grid: Sequence[RunSpec], out, *, figures: bool = True, command=None,
                       extra: dict | None = None) -> SuitePaths:
    """Write the suite's ``results.csv``, ``table.md``, ``figures/``, ``manifest.json`` under
    ``OUT/high-fidelity`` from the finished runs of ``grid``, and its section of ``OUT/report.html``."""
    from .outputs import atomic_write_text, write_csv, write_json
    from .report import load_runs, manifest, update_highfidelity_section

    folder = suite_folder(out)
    folder.mkdir(parents=True, exist_ok=True)
    records = load_runs(grid, folder)
    runs = [run_row(r) for r in records]
    circuits = circuit_rows(records)
    cols = list(runs[0]) if runs else ["run_id"]
    res = write_csv(folder / "results.csv", {k: np.array(["" if r.get(k) is None else r[k] for r in runs],
                                                         dtype=object) for k in cols})
    md = atomic_write_text(folder / "table.md", table_markdown(circuits, runs))
    figs = []
    if figures:
        (folder / "figures").mkdir(exist_ok=True)
        for track in dict.fromkeys(s.track for s in grid):
            figs += [p for p in (fig_mu(records, folder / "figures", track),
                                 fig_trajectories(records, folder / "figures", track)) if p is not None]
    man = manifest(grid, records, command, extra)
    man.update(suite=SUITE, figures=[str(p.relative_to(folder)) for p in figs], circuit_rows=circuits,
               run_rows=runs)
    mj = write_json(folder / "manifest.json", man)
    html_path = update_highfidelity_section(out)
    return SuitePaths(folder, res, md, mj, html_path, figs)
