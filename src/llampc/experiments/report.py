"""Reports of a sweep: ``results.csv``, the paper's tables beside ours, figures, ``report.html``,
``manifest.json``.

Everything here reads the run folders written by :mod:`llampc.experiments.sweep`
(``OUT/runs/<run_id>/summary.json`` and ``trace.csv``), so a report can be rebuilt at any time
(:func:`write_report`) from whatever runs have finished.

Table cells (per track, experiment, metric, controller) are the mean over seeds and the sample
standard deviation (``ddof = 1``; none with a single seed) of:

- ``lapK_s``: the K-th lap time of the runs that completed K laps;
- ``violation_s``, ``mean_deviation_m``: time off track and mean |deviation| from the race line over
  the race, of the runs that completed all their laps (the paper leaves these out, "x", for a
  controller that did not finish);
- ``avg_compute_time_s``: the mean controller step time of all runs on the track (all experiments).

Beside each cell: the paper's published number (:mod:`llampc.experiments.paper`) and the ratio of
the mean to the oracle's mean in the same row, ours and the paper's.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
import platform
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import __version__
from .metrics import change_end
from .outputs import (
    atomic_write_bytes,
    atomic_write_text,
    read_csv,
    write_csv,
    write_json,
)
from .paper import (
    COMPUTE_METRIC,
    METRIC_LABELS,
    METRICS,
    PAPER_COLUMNS,
    paper_table,
    paper_value,
)
from .provenance import fingerprint
from .sweep import RunSpec, dedupe, run_dir

TABLE_METRICS = METRICS
_FMT = {"lap1_s": 2, "lap2_s": 2, "lap3_s": 2, "violation_s": 2, "mean_deviation_m": 3,
        "avg_compute_time_s": 4}


# -- loading runs ------------------------------------------------------------------------------------
@dataclass
class RunRecord:
    """A run of the grid as found on disk: ``status`` is ``done``, ``failed`` or ``missing``."""

    spec: RunSpec
    status: str
    summary: dict | None = None
    error: str | None = None
    path: Path | None = None

    def trace(self) -> dict | None:
        p = None if self.path is None else self.path / "trace.csv"
        return read_csv(p) if p is not None and p.is_file() else None


def load_runs(grid: Sequence[RunSpec], out) -> list[RunRecord]:
    """The record of every run of ``grid`` in ``OUT/runs`` (missing runs included)."""
    recs = []
    for spec in dedupe(grid):
        d = run_dir(out, spec)
        if (d / "summary.json").is_file():
            recs.append(RunRecord(spec, "done", json.loads((d / "summary.json").read_text()), None, d))
        elif (d / "error.json").is_file():
            err = json.loads((d / "error.json").read_text())
            recs.append(RunRecord(spec, "failed", None, err.get("error", "?"), d))
        else:
            recs.append(RunRecord(spec, "missing", None, None, d))
    return recs


def dedupe_records(records: Sequence[RunRecord]) -> list[RunRecord]:
    """One record per ``run_id`` (a run shared by two groups is listed once)."""
    seen: dict[str, RunRecord] = {}
    for r in records:
        seen.setdefault(r.spec.run_id, r)
    return list(seen.values())


# -- results.csv -------------------------------------------------------------------------------------
def _scalar(v) -> bool:
    return v is None or isinstance(v, (str, int, float, bool, np.integer, np.floating, np.bool_))


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested dict -> flat dict with dotted keys (``step_time_ms.median``).

    Lists of scalars become one key per item, numbered from 1 (``lap_times_s.1`` is lap 1); an empty
    list becomes ``""`` under its own key; other lists are JSON strings.
    """
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif isinstance(v, (list, tuple)):
            if not v:
                out[key] = ""
            elif all(_scalar(x) for x in v):
                for i, x in enumerate(v, start=1):
                    out[f"{key}.{i}"] = x
            else:
                out[key] = json.dumps(v, default=str)
        else:
            out[key] = v
    return out


def results_rows(records: Sequence[RunRecord]) -> list[dict]:
    """One flat dict per run: identification columns, then every summary.json field flattened."""
    rows = []
    for r in records:
        s = r.spec
        row = {"run_id": s.run_id, "status": r.status, "group": s.group, "track": s.track,
               "scenario": s.scenario, "experiment": s.experiment, "controller_key": s.controller_key,
               "controller": s.controller, "seed": s.seed, "bank_size": s.bank_size, "window": s.window,
               "error": r.error or ""}
        if r.summary:
            for k, v in flatten({k: v for k, v in r.summary.items() if k not in ("spec", "run_id")}).items():
                row.setdefault(k, v)
        rows.append(row)
    return rows


def write_results_csv(path, records: Sequence[RunRecord]) -> Path:
    """``results.csv``: the union of the columns of :func:`results_rows` (first-seen order)."""
    rows = results_rows(dedupe_records(records))
    names: dict[str, None] = {}
    for row in rows:
        for k in row:
            names.setdefault(k, None)
    cols = {k: np.array(["" if row.get(k) is None else row.get(k, "") for row in rows], dtype=object)
            for k in names}
    return write_csv(path, cols)


# -- tables ------------------------------------------------------------------------------------------
@dataclass
class Cell:
    """One cell of a table: our mean and std over ``n`` of ``n_runs`` runs, the paper's number, ratios
    to the oracle's mean in the same row (ours, the paper's)."""

    mean: float | None
    std: float | None
    n: int
    n_runs: int
    paper: float | None
    ratio: float | None = None
    paper_ratio: float | None = None
    paper_has_column: bool = False


@dataclass
class Table:
    """The tables of one track: ``rows[(experiment, metric)] = {controller_key: Cell}``."""

    track: str
    controllers: list[str]
    labels: dict[str, str]
    rows: dict = field(default_factory=dict)


def _finished(summary: dict) -> bool:
    laps = summary.get("lap_times_s") or []
    target = summary.get("laps_target")
    if target is None:
        target = (summary.get("settings") or {}).get("laps", 3)
    return len(laps) >= int(target)


def run_metric(summary: dict, metric: str) -> float | None:
    """The value of a table metric for one run, or ``None`` when the run has none (see module doc)."""
    if metric.startswith("lap") and metric.endswith("_s") and metric[3:-2].isdigit():
        k = int(metric[3:-2])
        laps = summary.get("lap_times_s") or []
        return float(laps[k - 1]) if len(laps) >= k and laps[k - 1] is not None else None
    if metric == COMPUTE_METRIC:
        st = summary.get("step_time_ms") or {}
        v = st.get("mean")
        return None if v is None else float(v) / 1e3
    key = {"violation_s": "violation_time_s", "mean_deviation_m": "mean_deviation_m"}[metric]
    if not _finished(summary) or summary.get(key) is None:
        return None
    return float(summary[key])


def _stats(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    a = np.asarray(values, float)
    return float(a.mean()), (float(a.std(ddof=1)) if a.size > 1 else None)


def _label(key: str, spec: RunSpec) -> str:
    if key.endswith("-mc"):  # the paper's method (experiments.sweep.PAPER_METHOD_TABLES)
        return _label(key[:-3], spec) + " (min-curv.)"
    if key.endswith("-prior"):  # experiments.sweep.HONEST_PRIOR_TABLES
        return _label(key[:-6], spec) + " (prior paper)"
    if key == "oracle":
        return "Oracle"
    if key == "apacrace":
        return "APACRace"
    if key == "nominal":
        return "Nominal"
    if spec.controller == "lla":
        n = spec.bank_size
        return f"LLA-MPC N={n // 1000}K" if n % 1000 == 0 else f"LLA-MPC N={n}"
    return key


def compute_tables(records: Sequence[RunRecord]) -> list[Table]:
    """The paper's tables from the ``paper``-group runs: one :class:`Table` per track."""
    paper = [r for r in records if r.spec.group == "paper" and r.spec.experiment is not None]
    tables = []
    for track in dict.fromkeys(r.spec.track for r in paper):
        recs = [r for r in paper if r.spec.track == track]
        ctrls = list(dict.fromkeys(r.spec.controller_key for r in recs))
        labels = {c: _label(c, next(r.spec for r in recs if r.spec.controller_key == c)) for c in ctrls}
        t = Table(track, ctrls, labels)
        exps = sorted({r.spec.experiment for r in recs})
        laps = max(int(r.spec.settings.get("laps", 3)) for r in recs)
        metrics = [m for m in TABLE_METRICS if not (m.startswith("lap") and int(m[3:-2]) > laps)]
        n_lap = min(laps, 3)
        metrics[n_lap:n_lap] = [f"lap{k}_s" for k in range(4, laps + 1)]  # more laps than the paper's 3
        rows = [(e, m) for e in exps for m in metrics] + [("all", COMPUTE_METRIC)]
        for exp, metric in rows:
            cells = {}
            for c in ctrls:
                sel = [r for r in recs if r.spec.controller_key == c and (exp == "all" or r.spec.experiment == exp)]
                vals = [v for r in sel if r.summary is not None
                        for v in [run_metric(r.summary, metric)] if v is not None]
                mean, std = _stats(vals)
                cells[c] = Cell(mean, std, len(vals), len(sel), paper_value(track, exp, metric, c),
                                paper_has_column=c in PAPER_COLUMNS and any(k[0] == track for k in paper_table()))
            o = cells.get("oracle")
            for cell in cells.values():
                if o is not None and o.mean and cell.mean is not None:
                    cell.ratio = cell.mean / o.mean
                if o is not None and o.paper and cell.paper is not None:
                    cell.paper_ratio = cell.paper / o.paper
            t.rows[(exp, metric)] = cells
        tables.append(t)
    return tables


def _f(v, digits) -> str:
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def format_cell(cell: Cell, metric: str) -> str:
    """``7.71 ± 0.05 (paper 7.76)``; ``×`` for no value; ``n=7/10`` when some runs have none."""
    d = _FMT.get(metric, 3)
    if cell.mean is None:
        ours = "×" if cell.n_runs else "–"
    else:
        ours = _f(cell.mean, d) + (f" ± {_f(cell.std, d)}" if cell.std is not None else "")
    if cell.n_runs and cell.n < cell.n_runs:
        ours += f" (n={cell.n}/{cell.n_runs})"
    paper = _f(cell.paper, d) if cell.paper is not None else ("×" if cell.paper_has_column else "–")
    return f"{ours} (paper {paper})"


def format_ratio(cell: Cell) -> str:
    ours = _f(cell.ratio, 3) or "–"
    paper = _f(cell.paper_ratio, 3) or "–"
    return f"{ours} (paper {paper})"


def _columns(t: Table) -> list[tuple[str, str, str]]:
    """``(header, controller, kind)`` with kind ``cell`` or ``ratio`` (every non-oracle controller)."""
    cols = []
    for c in t.controllers:
        cols.append((t.labels[c], c, "cell"))
        if c != "oracle" and "oracle" in t.controllers:
            cols.append((f"{t.labels[c]} / Oracle", c, "ratio"))
    return cols


def _row_label(exp, metric) -> str:
    if metric not in METRIC_LABELS and metric.startswith("lap"):
        return f"Lap {metric[3:-2]} time [s]"
    return METRIC_LABELS.get(metric, metric)


def tables_markdown(tables: Sequence[Table]) -> str:
    """The tables in the paper's layout (experiment blocks, metric rows, controller columns)."""
    lines = ["# Results beside the paper's Tables II (ETHZ) and III (ETHZMobil)", "",
             "Each cell: our mean ± sample std over seeds (paper's published number); `/ Oracle` columns: "
             "ratio of the mean to the Oracle's mean in the same row (the paper's ratio). × = no finished "
             "run (paper: did not finish), – = no such number; `n=a/b` = only a of b runs have the value.", ""]
    if tables:
        lines += ["## At a glance", "", headline_markdown(tables), ""]
    for t in tables:
        cols = _columns(t)
        lines += [f"## {t.track}", ""]
        lines.append("| | " + " | ".join(h for h, _, _ in cols) + " |")
        lines.append("|---|" + "---|" * len(cols))
        last_exp = None
        for (exp, metric), cells in t.rows.items():
            if exp != last_exp:
                title = f"**Experiment {exp}**" if exp != "all" else "**All experiments**"
                lines.append(f"| {title} |" + " |" * len(cols))
                last_exp = exp
            vals = [format_cell(cells[c], metric) if kind == "cell" else format_ratio(cells[c])
                    for _, c, kind in cols]
            lines.append(f"| {_row_label(exp, metric)} | " + " | ".join(vals) + " |")
        lines.append("")
    return "\n".join(lines)


HEADLINE_CONTROLLERS = {"oracle": "Oracle", "lla20k": "LLA-MPC N=20K", "apacrace": "APACRace"}
"""Controllers of the report's headline (those with a flying lap in the paper) and their labels."""


def headline_rows(tables: Sequence[Table]) -> list[tuple[str, list[str]]]:
    """The result at a glance, per track: the flying lap (lap 2 of experiment 1), the range of
    time off track over the experiments and the compute time per step, ours beside the paper's,
    for :data:`HEADLINE_CONTROLLERS`. Returns ``(row label, [cell per controller])``."""
    rows = []
    for t in tables:
        ctrls = [c for c in HEADLINE_CONTROLLERS if c in t.controllers]
        lap = t.rows.get((1, "lap2_s"), {})
        rows.append((f"{t.track}: flying lap (exp. 1, lap 2) [s]",
                     [format_cell(lap[c], "lap2_s") if c in lap else "–" for c in ctrls]))
        off = [cells for (exp, m), cells in t.rows.items() if m == "violation_s" and exp != "all"]
        rows.append((f"{t.track}: time off track, 3 laps [s] (range over experiments)",
                     [_range_cell([o[c] for o in off if c in o]) for c in ctrls]))
        comp = t.rows.get(("all", COMPUTE_METRIC), {})
        rows.append((f"{t.track}: compute time per step [ms]",
                     [_ms_cell(comp[c]) if c in comp else "–" for c in ctrls]))
    return rows


def _range_cell(cells: Sequence[Cell]) -> str:
    ours = [c.mean for c in cells if c.mean is not None]
    paper = [c.paper for c in cells if c.paper is not None]
    return f"{_span(ours)} (paper {_span(paper) if paper else '–'})"


def _span(v: Sequence[float]) -> str:
    """``"a"`` or ``"a-b"`` for the values ``v`` (2 decimals); ``"×"`` for none."""
    return "×" if not v else (f"{min(v):.2f}" if min(v) == max(v) else f"{min(v):.2f}-{max(v):.2f}")


def _ms_cell(cell: Cell) -> str:
    ours = "×" if cell.mean is None else f"{cell.mean * 1e3:.1f}"
    return f"{ours} (paper {'–' if cell.paper is None else f'{cell.paper * 1e3:.0f}'})"


def headline_markdown(tables: Sequence[Table]) -> str:
    """:func:`headline_rows` as a markdown table (the first thing ``tables.md`` shows)."""
    ctrls = [c for c in HEADLINE_CONTROLLERS if tables and c in tables[0].controllers]
    lines = ["| | " + " | ".join(HEADLINE_CONTROLLERS[c] for c in ctrls) + " |", "|---|" + "---|" * len(ctrls)]
    lines += [f"| {label} | " + " | ".join(vals) + " |" for label, vals in headline_rows(tables)]
    return "\n".join(lines)


def headline_html(tables: Sequence[Table]) -> str:
    ctrls = [c for c in HEADLINE_CONTROLLERS if tables and c in tables[0].controllers]
    parts = ["<table><tr><th></th>" + "".join(f"<th>{HEADLINE_CONTROLLERS[c]}</th>" for c in ctrls) + "</tr>"]
    parts += [f"<tr><td>{html.escape(label)}</td>" + "".join(f"<td>{html.escape(v)}</td>" for v in vals) + "</tr>"
              for label, vals in headline_rows(tables)]
    return "".join(parts) + "</table>"


def tables_columns(tables: Sequence[Table]) -> dict[str, list]:
    """``tables.csv`` columns: one row per (track, experiment, metric) as in the paper; per controller
    ``<c>_mean, <c>_std, <c>_n, <c>_runs, <c>_paper, <c>_ratio_oracle, <c>_paper_ratio_oracle``."""
    ctrls = list(dict.fromkeys(c for t in tables for c in t.controllers))
    cols: dict[str, list] = {"track": [], "experiment": [], "metric": []}
    for c in ctrls:
        for suffix in ("mean", "std", "n", "runs", "paper", "ratio_oracle", "paper_ratio_oracle"):
            cols[f"{c}_{suffix}"] = []
    for t in tables:
        for (exp, metric), cells in t.rows.items():
            cols["track"].append(t.track)
            cols["experiment"].append(exp)
            cols["metric"].append(metric)
            for c in ctrls:
                cell = cells.get(c)
                vals = (None,) * 7 if cell is None else (cell.mean, cell.std, cell.n, cell.n_runs, cell.paper,
                                                         cell.ratio, cell.paper_ratio)
                for suffix, v in zip(("mean", "std", "n", "runs", "paper", "ratio_oracle", "paper_ratio_oracle"), vals,
                                    strict=True):
                    cols[f"{c}_{suffix}"].append("" if v is None else v)
    return {k: np.array(v, dtype=object) for k, v in cols.items()}


def tables_html(tables: Sequence[Table]) -> str:
    parts = []
    for t in tables:
        cols = _columns(t)
        parts.append(f"<h3>{html.escape(t.track)}</h3><table><tr><th></th>"
                     + "".join(f"<th>{html.escape(h)}</th>" for h, _, _ in cols) + "</tr>")
        last_exp = None
        for (exp, metric), cells in t.rows.items():
            if exp != last_exp:
                title = f"Experiment {exp}" if exp != "all" else "All experiments"
                parts.append(f'<tr class="block"><td colspan="{len(cols) + 1}">{title}</td></tr>')
                last_exp = exp
            vals = [format_cell(cells[c], metric) if kind == "cell" else format_ratio(cells[c]) for _, c, kind in cols]
            parts.append(f"<tr><td>{html.escape(_row_label(exp, metric))}</td>"
                         + "".join(f"<td>{html.escape(v)}</td>" for v in vals) + "</tr>")
        parts.append("</table>")
    return "\n".join(parts)


# -- figures -----------------------------------------------------------------------------------------
def _plt():
    from .plots import _plt as p

    return p()


def _first_done(records, **want) -> RunRecord | None:
    """The done run of lowest seed matching ``want`` (spec attributes)."""
    sel = [r for r in records if r.status == "done" and all(getattr(r.spec, k) == v for k, v in want.items())]
    return min(sel, key=lambda r: r.spec.seed) if sel else None


def _lla_keys(records) -> list[str]:
    keys = {r.spec.controller_key: r.spec.bank_size for r in records if r.spec.controller == "lla"}
    return sorted(keys, key=lambda k: -keys[k])


_TRACK_OBJ: dict = {}


def _track_and_line(spec: RunSpec):
    ref = spec.settings["track"]
    if ref not in _TRACK_OBJ:
        from ..tracks import load_track

        track = load_track(ref)
        try:
            from ..planning import plan_track

            line = plan_track(track)[0]
        except Exception:  # the race line is decoration here
            line = None
        _TRACK_OBJ[ref] = (track, line)
    return _TRACK_OBJ[ref]


def fig_mu(records, fig_dir, track: str) -> Path | None:
    """mu estimate vs truth over time, one panel per experiment (paper Fig. "mu estimations")."""
    paper = [r for r in records if r.spec.group == "paper" and r.spec.track == track]
    exps = sorted({r.spec.experiment for r in paper})
    keys = [k for k in (_lla_keys(paper)[:1] + ["apacrace", "oracle"])]
    panels = []
    for e in exps:
        runs = [(k, _first_done(paper, experiment=e, controller_key=k)) for k in keys]
        runs = [(k, r) for k, r in runs if r is not None]
        if runs:
            panels.append((e, runs))
    if not panels:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(panels), 1, figsize=(7.5, 2.6 * len(panels)), squeeze=False)
    colors = {"oracle": "goldenrod", "apacrace": "tab:red"}
    for ax, (e, runs) in zip(axes[:, 0], panels, strict=True):
        truth_done = False
        for k, r in runs:
            tr = r.trace()
            if tr is None or not len(tr.get("t", [])):
                continue
            if not truth_done:
                ax.plot(tr["t"], tr["mu_true"], color="k", lw=1.8, label="true")
                truth_done = True
            ax.plot(tr["t"], tr["mu_est"], lw=1.1, color=colors.get(k, "tab:blue"),
                    ls="--" if k == "oracle" else "-", label=f"{k} (seed {r.spec.seed})")
        ax.set_title(f"{track}: experiment {e}", fontsize=9)
        ax.set_ylabel("mu")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("t [s]")
    p = Path(fig_dir) / f"mu_{track}.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def fig_trajectories(records, fig_dir, track: str, experiment: int) -> Path | None:
    """One panel per controller: the path coloured by speed (paper Figs. 5-7)."""
    paper = [r for r in records if r.spec.group == "paper" and r.spec.track == track]
    keys = list(dict.fromkeys(r.spec.controller_key for r in paper))
    runs = [r for k in keys for r in [_first_done(paper, experiment=experiment, controller_key=k)] if r is not None]
    runs = [(r, tr) for r in runs for tr in [r.trace()] if tr is not None and len(tr.get("t", [])) > 1]
    if not runs:
        return None
    from .plots import trajectory_plot

    plt = _plt()
    n = len(runs)
    ncol = min(n, 3)
    nrow = math.ceil(n / ncol)
    c = _track_and_line(runs[0][0].spec)[0].centre
    aspect = float(np.ptp(c[:, 1]) + 0.6) / float(np.ptp(c[:, 0]) + 0.6)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol + 1.0, (4.6 * aspect + 0.7) * nrow + 0.4),
                             squeeze=False, constrained_layout=True)
    vmax = max(float(np.nanmax(np.hypot(tr["vx"], tr["vy"]))) for _, tr in runs)
    lc = None
    for ax, (r, tr) in zip(axes.ravel(), runs, strict=False):  # a grid may hold more axes than runs
        track_obj, line = _track_and_line(r.spec)
        laps = ", ".join(f"{v:.2f}" for v in (r.summary.get("lap_times_s") or []))
        lc = trajectory_plot(ax, track_obj, line, tr, f"{r.spec.controller_key} (seed {r.spec.seed}) laps [{laps}] s")
        lc.set_clim(0.0, vmax)
        ax.title.set_fontsize(8)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle(f"{track}: experiment {experiment}", fontsize=10)
    if lc is not None:
        fig.colorbar(lc, ax=axes.ravel().tolist(), label="speed [m/s]", shrink=0.9)
    p = Path(fig_dir) / f"trajectories_{track}_exp{experiment}.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def sweep_points(records, group: str, param: str) -> list[tuple[int, float, float | None, int]]:
    """``(value, mean, std, n)`` of ``mpc_cost_mean`` over seeds for each N (``param="N"``) or W."""
    pts: dict[int, list[float]] = {}
    for r in records:
        if r.spec.group != group or r.status != "done":
            continue
        v = r.summary.get("mpc_cost_mean")
        if v is None:
            continue
        x = r.spec.bank_size if param == "N" else r.spec.window
        pts.setdefault(int(x), []).append(float(v))
    return [(x, *_stats(vals), len(vals)) for x, vals in sorted(pts.items())]


def fig_sweep(records, fig_dir, group: str, param: str) -> Path | None:
    """MPC cost (mean over the race) vs bank size N or window W, mean ± std over seeds."""
    pts = sweep_points(records, group, param)
    if not pts:
        return None
    plt = _plt()
    x = np.array([p[0] for p in pts], float)
    y = np.array([p[1] for p in pts], float)
    e = np.array([p[2] if p[2] is not None else 0.0 for p in pts], float)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.errorbar(x, y, yerr=e, marker="o", capsize=3)
    ax.set_xscale("log")
    ax.set_xlabel("bank size N" if param == "N" else "look-back window W [steps]")
    ax.set_ylabel("mean MPC cost")
    ax.grid(alpha=0.3, which="both")
    track = next((r.spec.track for r in records if r.spec.group == group), "")
    scen = next((r.spec.scenario for r in records if r.spec.group == group), "")
    ax.set_title(f"MPC cost vs {param} ({track}, {scen}; mean ± std over seeds)", fontsize=9)
    p = Path(fig_dir) / f"cost_vs_{param}.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


# -- the paper's honest prior: mu error and laps against N and W (issue 15) ---------------------------
PRIOR_GROUPS = {"sweep-prior-n": "N", "sweep-prior-w": "W"}
"""The groups of :func:`~llampc.experiments.sweep.prior_sweep_grid` and their swept parameter."""
PRIOR_KINDS = (("fixed", "fixed bank (argmin)"), ("fit", "fit"))
_PRIOR_FIELDS = ("err2", "errD", "lap_pct", "off")


def _prior_kind(key: str) -> str | None:
    """``fixed`` / ``fit`` for the honest-prior sweep columns (``lla20k-prior-fixed`` / ``lla20k-prior``)."""
    return "fixed" if key.endswith("-prior-fixed") else "fit" if key.endswith("-prior") else None


def prior_run_metrics(record: RunRecord, oracle_laps: Sequence[float] | None) -> dict | None:
    """``err2`` (mean |mu error| from 2 s), ``errD`` (from 0.5 s after the friction change), ``lap_pct``
    (the worst lap against the Oracle's [%]; ``inf`` when the race did not finish; NaN without an
    Oracle), ``off`` (time off track [s]) of one run; None without a trace."""
    tr = record.trace()
    if tr is None or not len(tr.get("t", [])):
        return None
    t, err = tr["t"], np.abs(tr["mu_est"] - tr["mu_true"])
    end = change_end(t, tr["mu_true"])
    late = t >= (end + 0.5 if end is not None else np.inf)
    laps = record.summary.get("lap_times_s") or []
    lap = float("nan")
    if oracle_laps:
        lap = (float("inf") if not _finished(record.summary)
               else max((a / b - 1.0) * 100.0 for a, b in zip(laps, oracle_laps, strict=False)))
    return {"err2": float(np.mean(err[t >= 2.0])) if np.any(t >= 2.0) else float("nan"),
            "errD": float(np.mean(err[late])) if np.any(late) else float("nan"),
            "lap_pct": lap, "off": float(record.summary.get("violation_time_s") or 0.0)}


def prior_sweep_rows(records, group: str) -> list[dict]:
    """One row per swept value of ``group``: per kind (``fixed``, ``fit``) the seeds' mean and worst of
    :func:`prior_run_metrics` (``KIND_FIELD`` and ``KIND_FIELD_max``), ``KIND_n`` (runs done) and
    ``KIND_dnf`` (runs that did not finish)."""
    param = PRIOR_GROUPS[group]
    sel = [r for r in records if r.spec.group == group and r.status == "done"]
    orc = {(r.spec.track, r.spec.scenario): r.summary.get("lap_times_s") for r in records
           if r.spec.controller_key == "oracle" and r.status == "done" and _finished(r.summary)}
    cells: dict[int, dict[str, list[dict]]] = {}
    for r in sel:
        kind = _prior_kind(r.spec.controller_key)
        m = None if kind is None else prior_run_metrics(r, orc.get((r.spec.track, r.spec.scenario)))
        if m is not None:
            x = r.spec.bank_size if param == "N" else r.spec.window
            cells.setdefault(int(x), {}).setdefault(kind, []).append(m)
    rows = []
    for x in sorted(cells):
        row: dict = {param: x}
        for kind, _ in PRIOR_KINDS:
            ms = cells[x].get(kind, [])
            row[f"{kind}_n"] = len(ms)
            row[f"{kind}_dnf"] = sum(not math.isfinite(m["lap_pct"]) and m["lap_pct"] > 0 for m in ms)
            for f in _PRIOR_FIELDS:
                v = np.array([m[f] for m in ms], float)
                fin = v[np.isfinite(v)]
                row[f"{kind}_{f}"] = float(fin.mean()) if fin.size else float("nan")
                row[f"{kind}_{f}_max"] = float(fin.max()) if fin.size else float("nan")
        rows.append(row)
    return rows


def _prior_cell(row: dict, kind: str, f: str) -> str:
    mean, worst, n = row[f"{kind}_{f}"], row[f"{kind}_{f}_max"], row[f"{kind}_n"]
    if not n:
        return "–"
    fmt = "+.2f" if f == "lap_pct" else ".2f" if f == "off" else ".3f"
    txt = "–" if not math.isfinite(mean) else f"{mean:{fmt}}" + (f" [{worst:{fmt}}]" if n > 1 else "")
    if f == "lap_pct" and row[f"{kind}_dnf"]:
        txt += f" ({row[f'{kind}_dnf']}/{n} did not finish)"
    return txt


def prior_sweep_table(records) -> list[tuple[str, list[str], list[list[str]]]]:
    """``(title, header, rows)`` of each honest-prior sweep that has runs."""
    out = []
    for group, param in PRIOR_GROUPS.items():
        rows = prior_sweep_rows(records, group)
        if not rows:
            continue
        scen = next(r.spec for r in records if r.spec.group == group)
        head = [param] + [f"{label}: {f}" for _, label in PRIOR_KINDS
                          for f in ("err2", "errD", "worst lap vs Oracle [%]", "off [s]")] + ["seeds"]
        body = [[str(row[param])] + [_prior_cell(row, k, f) for k, _ in PRIOR_KINDS for f in _PRIOR_FIELDS]
                + [f"{row['fixed_n']} / {row['fit_n']}"] for row in rows]
        out.append((f"mu error and laps against {param}: prior paper, {scen.track} {scen.scenario}", head, body))
    return out


_PRIOR_NOTE = ("`[bank] prior = \"paper\"` (all eight parameters uniform in [0.1, 2.5] x nominal). Fixed bank: the "
               "paper's estimator (mu and the MPC's model from the window's argmin, K = 1); fit: `[refine] enabled "
               "= true`. err2: mean |mu error| from 2 s; errD: from 0.5 s after the friction change; worst lap: "
               "the largest lap-time difference to the Oracle's lap; mean over the seeds [worst seed].")


def prior_sweep_markdown(records) -> str:
    """The honest-prior sweep tables as Markdown ('' without runs)."""
    tables = prior_sweep_table(records)
    if not tables:
        return ""
    parts = ["# The paper's honest prior: mu error and laps against N and W", "", _PRIOR_NOTE, ""]
    for title, head, body in tables:
        parts += [f"## {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        parts += ["| " + " | ".join(r) + " |" for r in body] + [""]
    return "\n".join(parts)


def prior_sweep_html(records) -> list[str]:
    """The honest-prior sweep section of the report (empty without runs)."""
    tables = prior_sweep_table(records)
    if not tables:
        return []
    parts = ["<h2>The paper's honest prior: mu error and laps against N and W</h2>",
             f"<p>{html.escape(_PRIOR_NOTE).replace('`', '')}</p>"]
    for title, head, body in tables:
        parts.append(f"<h3>{html.escape(title)}</h3><table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head)
                     + "</tr>" + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
                     + "</table>")
    return parts


def fig_prior_sweep(records, fig_dir, group: str) -> Path | None:
    """err2 and the worst lap against the Oracle vs N or W, fixed bank and fit (mean, bars: the seeds'
    range to the worst); a race that did not finish is drawn at the top of the lap panel."""
    rows = prior_sweep_rows(records, group)
    if not rows:
        return None
    param = PRIOR_GROUPS[group]
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6))
    x = np.array([r[param] for r in rows], float)
    for (kind, label), c in zip(PRIOR_KINDS, ("tab:red", "tab:blue"), strict=True):
        for ax, f in ((a1, "err2"), (a2, "lap_pct")):
            y = np.array([r[f"{kind}_{f}"] for r in rows], float)
            hi = np.array([r[f"{kind}_{f}_max"] for r in rows], float) - y
            ok = np.isfinite(y)
            ax.errorbar(x[ok], y[ok], yerr=[np.zeros(ok.sum()), np.nan_to_num(hi[ok])], marker="o", capsize=3,
                        color=c, label=label)
        dnf = np.array([r[f"{kind}_dnf"] > 0 for r in rows])
        if dnf.any():
            a2.plot(x[dnf], np.full(dnf.sum(), 0.98), "x", color=c, ms=9, transform=a2.get_xaxis_transform(),
                    label=f"{label}: did not finish")
    for ax in (a1, a2):
        ax.set_xscale("log")
        ax.set_xlabel("bank size N" if param == "N" else "look-back window W [steps]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    a1.set_yscale("log")
    a1.set_ylabel("mean |mu error| from 2 s")
    a2.set_ylabel("worst lap vs Oracle [%]")
    a2.axhline(1.0, color="k", lw=0.8, ls=":")
    spec = next(r.spec for r in records if r.spec.group == group)
    fig.suptitle(f"prior paper: mu error and laps vs {param} ({spec.track}, {spec.scenario}; mean, bar to the "
                 f"worst seed)", fontsize=9)
    p = Path(fig_dir) / f"prior_vs_{param}.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def animate_race(record: RunRecord, path, frames: int = 100, fps: int = 12) -> Path | None:
    """An animated GIF of one race: the car on the track, its trail coloured by speed, mu est / true."""
    tr = record.trace()
    if tr is None or len(tr.get("t", [])) < 2:
        return None
    from matplotlib.animation import FuncAnimation, PillowWriter

    from .plots import draw_track

    plt = _plt()
    track, line = _track_and_line(record.spec)
    n = len(tr["t"])
    idx = np.unique(np.linspace(0, n - 1, min(frames, n)).round().astype(int))
    v = np.hypot(tr["vx"], tr["vy"])
    fig, ax = plt.subplots(figsize=(5.5, 4.8))
    draw_track(ax, track, line)
    trail = ax.scatter([], [], c=[], s=4, cmap="viridis", vmin=0.0, vmax=float(np.nanmax(v)) or 1.0)
    car, = ax.plot([], [], "o", color="tab:red", ms=6)
    text = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", fontsize=8, family="monospace")
    ax.set_title(f"{record.spec.controller_key} on {record.spec.track} ({record.spec.scenario}, seed "
                 f"{record.spec.seed}); trail coloured by speed", fontsize=8)
    ax.set_axis_off()  # tick labels would dominate the drawing time of every frame
    fig.tight_layout()

    def draw(i):
        k = idx[i]
        trail.set_offsets(np.column_stack([tr["x"][:k + 1], tr["y"][:k + 1]]))
        trail.set_array(v[:k + 1])
        car.set_data([tr["x"][k]], [tr["y"][k]])
        text.set_text(f"t {tr['t'][k]:6.2f} s  lap {int(tr['lap'][k]) + 1}\n"
                      f"v {v[k]:4.2f} m/s\nmu est {tr['mu_est'][k]:.3f} true {tr['mu_true'][k]:.3f}")
        return trail, car, text

    anim = FuncAnimation(fig, draw, frames=len(idx), blit=False)
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.gif")
    anim.save(tmp, writer=PillowWriter(fps=fps), dpi=70)
    plt.close(fig)
    tmp.replace(path)
    return path


def _gif_record(records) -> RunRecord | None:
    paper = [r for r in records if r.spec.group == "paper"]
    pool = paper or list(records)
    lla = _lla_keys(pool)
    for want in ([dict(controller_key=lla[0], experiment=2)] if lla else []) + \
                ([dict(controller_key=lla[0])] if lla else []) + [{}]:
        sel = [r for r in pool if r.status == "done" and all(getattr(r.spec, k) == v for k, v in want.items())]
        if sel:
            first_track = sel[0].spec.track
            return min((r for r in sel if r.spec.track == first_track), key=lambda r: r.spec.seed)
    return None


def make_figures(records, fig_dir, gif: bool = True, gif_frames: int = 100) -> list[Path]:
    """Every figure the runs allow (missing runs are skipped, not an error)."""
    fig_dir = Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    out = []
    paper = [r for r in records if r.spec.group == "paper"]
    for track in dict.fromkeys(r.spec.track for r in paper):
        out.append(fig_mu(records, fig_dir, track))
        for e in sorted({r.spec.experiment for r in paper if r.spec.track == track}):
            out.append(fig_trajectories(records, fig_dir, track, e))
    out.append(fig_sweep(records, fig_dir, "sweep-n", "N"))
    out.append(fig_sweep(records, fig_dir, "sweep-w", "W"))
    out += [fig_prior_sweep(records, fig_dir, g) for g in PRIOR_GROUPS]
    if gif:
        rec = _gif_record(records)
        if rec is not None:
            out.append(animate_race(rec, fig_dir / "race.gif", frames=gif_frames))
    return [p for p in out if p is not None]


# -- manifest and HTML -------------------------------------------------------------------------------
def _git_commit() -> str | None:
    try:
        root = Path(__file__).resolve().parents[3]
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return r.stdout.strip() or None if r.returncode == 0 else None
    except Exception:
        return None


def rerunnable_command(argv: Sequence[str]) -> str:
    """The command a reader can rerun: ``llampc <arguments>`` whatever path started the CLI
    (``sys.argv[0]`` is the absolute path of an entry point or of ``cli/main.py``)."""
    argv = list(argv)
    first = Path(argv[0]).name if argv else ""
    if first in ("llampc", "main.py", "__main__.py", "-m", "-c") or first.startswith("llampc"):
        argv = ["llampc", *argv[1:]]
    return shlex.join(argv)


def manifest(grid: Sequence[RunSpec], records: Sequence[RunRecord], command: Sequence[str] | None = None,
             extra: dict | None = None) -> dict:
    """The command to rerun, package version, date, platform, the :func:`fingerprint` of what
    shapes the numbers beyond llampc's code, and the grid of the report."""
    unique = {r.spec.run_id: r.status for r in records}
    counts = {k: sum(v == k for v in unique.values()) for k in ("done", "failed", "missing")}
    grid = dedupe(grid)
    return {
        "command": rerunnable_command(command if command is not None else sys.argv),
        "llampc_version": __version__,
        "git_commit": _git_commit(),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "fingerprint": fingerprint(),
        "counts": counts,
        "grid_summary": {
            "runs": len(dedupe(grid, across_groups=True)),
            "groups": sorted({s.group for s in grid}),
            "tracks": list(dict.fromkeys(s.track for s in grid)),
            "scenarios": list(dict.fromkeys(s.scenario for s in grid)),
            "controllers": list(dict.fromkeys(s.controller_key for s in grid)),
            "seeds": sorted({s.seed for s in grid}),
        },
        "grid": [s.to_dict() for s in grid],
        **(extra or {}),
    }


_CSS = """body{font-family:sans-serif;max-width:1300px;margin:1em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;font-size:12px;margin-bottom:1em}td,th{border:1px solid #bbb;padding:2px 6px}
tr.block td{background:#eee;font-weight:bold}img{max-width:100%;border:1px solid #ddd;margin:4px 0}
code{background:#f3f3f3;padding:1px 3px}"""


def _img(path: Path) -> str:
    mime = "image/gif" if path.suffix == ".gif" else "image/png"
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<figure><img alt="{html.escape(path.name)}" src="data:{mime};base64,{data}"><figcaption>{html.escape(path.name)}</figcaption></figure>'


def report_html(tables, records, figures: Sequence[Path], man: dict) -> str:
    """One self-contained page: tables, figures inlined as base64, failures, provenance."""
    c = man.get("counts", {})
    fails = dedupe_records([r for r in records if r.status == "failed"])
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>llampc reproduce</title>"
             f"<style>{_CSS}</style></head><body>",
             "<h1>LLA-MPC reproduction</h1>",
             *(["<h2>At a glance</h2>", headline_html(tables)] if tables else []),
             f"<p><code>{html.escape(man.get('command', ''))}</code><br>llampc {html.escape(str(man.get('llampc_version')))}"
             f" (commit {html.escape(str(man.get('git_commit')))}), {html.escape(str(man.get('date')))}, "
             f"{html.escape(str(man.get('platform')))}</p>",
             f"<p>runs: {c.get('done', 0)} done, {c.get('failed', 0)} failed, {c.get('missing', 0)} missing "
             f"of {sum(c.values())} (backend {html.escape(str(man.get('backend', '?')))}, "
             f"{html.escape(str(man.get('workers', '?')))} workers: compute times are measured with that many "
             f"races in parallel on this machine).</p>",
             "<h2>Tables (ours beside the paper's)</h2>",
             "<p>Each cell: our mean ± sample std over seeds (paper's number). <i>/ Oracle</i>: ratio of the "
             "mean to the Oracle's mean in the row (paper's ratio). × = no finished run, – = no number.</p>",
             tables_html(tables) if tables else "<p>No runs of the paper grid.</p>",
             "<h2>Figures</h2>"]
    parts += [_img(p) for p in figures if p.is_file()]
    parts += prior_sweep_html(records)
    if fails:
        parts.append("<h2>Failed runs</h2><table><tr><th>run</th><th>error</th></tr>")
        parts += [f"<tr><td>{html.escape(r.spec.run_id)}</td><td>{html.escape(r.error or '')}</td></tr>" for r in fails]
        parts.append("</table>")
    parts.append("</body></html>")
    return "\n".join(parts)


@dataclass
class ReportPaths:
    results_csv: Path
    tables_md: Path
    tables_csv: Path
    report_html: Path
    manifest_json: Path
    figures: list[Path]


def write_report(grid: Sequence[RunSpec], out, *, figures: bool = True, gif: bool = True,
                 gif_frames: int = 100, command: Sequence[str] | None = None, extra: dict | None = None) -> ReportPaths:
    """Write results.csv, tables.md, tables.csv, figures/, report.html, manifest.json into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records = load_runs(grid, out)
    tables = compute_tables(records)
    res = write_results_csv(out / "results.csv", records)
    md = atomic_write_text(out / "tables.md", tables_markdown(tables))
    tc = write_csv(out / "tables.csv", tables_columns(tables)) if tables else atomic_write_text(out / "tables.csv", "track,experiment,metric\n")
    figs = make_figures(records, out / "figures", gif=gif, gif_frames=gif_frames) if figures else []
    prior_md = prior_sweep_markdown(records)
    if prior_md:
        atomic_write_text(out / "prior_sweep.md", prior_md)
    man = manifest(grid, records, command, extra)
    man["figures"] = [str(p.relative_to(out)) for p in figs]
    mj = write_json(out / "manifest.json", man)
    page = with_highfidelity_section(report_html(tables, records, figs, man), out)
    rh = atomic_write_bytes(out / "report.html", page.encode("utf-8"))
    return ReportPaths(res, md, tc, rh, mj, figs)


# -- the high-fidelity suite's section (llampc.experiments.hifi_suite) ------------------------------
HIGHFIDELITY_BEGIN, HIGHFIDELITY_END = "<!-- high-fidelity section -->", "<!-- /high-fidelity section -->"
"""The markers around the high-fidelity section of ``report.html`` (replaced as a whole)."""


def _rows_html(rows: Sequence[dict]) -> str:
    if not rows:
        return "<p>No runs.</p>"
    cols = list(dict.fromkeys(k for r in rows for k in r))
    fmt = lambda v: "–" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    return ("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "</tr>"
            + "".join("<tr>" + "".join(f"<td>{html.escape(fmt(r.get(c)))}</td>" for c in cols) + "</tr>"
                      for r in rows) + "</table>")


def highfidelity_html(out) -> str:
    """The high-fidelity section (between :data:`HIGHFIDELITY_BEGIN` / ``END``) from
    ``OUT/high-fidelity/manifest.json`` and its figures; ``""`` when the suite has not run."""
    folder = Path(out) / "high-fidelity"
    try:
        man = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return ""
    c = man.get("counts", {})
    runs = [{k: v for k, v in r.items() if k != "run_id"} for r in man.get("run_rows", [])]
    parts = [HIGHFIDELITY_BEGIN, "<section id='high-fidelity'><h2>High-fidelity suite (full-size car, "
             "CommonRoad multibody plant)</h2>",
             f"<p><code>{html.escape(str(man.get('command', '')))}</code><br>llampc "
             f"{html.escape(str(man.get('llampc_version')))} (commit {html.escape(str(man.get('git_commit')))}), "
             f"{html.escape(str(man.get('date')))}; runs: {c.get('done', 0)} done, {c.get('failed', 0)} failed, "
             f"{c.get('missing', 0)} missing. Tables and run folders: <code>high-fidelity/</code>.</p>",
             "<h3>Per circuit and controller</h3>", _rows_html(man.get("circuit_rows", [])),
             "<h3>Runs</h3>", _rows_html(runs), "<h3>Figures</h3>"]
    parts += [_img(folder / f) for f in man.get("figures", []) if (folder / f).is_file()]
    parts += ["</section>", HIGHFIDELITY_END]
    return "\n".join(parts)


def with_highfidelity_section(page: str, out) -> str:
    """``page`` (an HTML report) with its high-fidelity section replaced by :func:`highfidelity_html`
    (inserted before ``</body>`` when it has none; removed when the suite has not run)."""
    section = highfidelity_html(out)
    start, end = page.find(HIGHFIDELITY_BEGIN), page.find(HIGHFIDELITY_END)
    if 0 <= start < end:
        return page[:start] + section + page[end + len(HIGHFIDELITY_END):]
    at = page.rfind("</body>")
    at = len(page) if at < 0 else at
    return page[:at] + section + ("\n" if section else "") + page[at:]


def update_highfidelity_section(out) -> Path:
    """Write the high-fidelity section into ``OUT/report.html`` (a page of its own when there is none)."""
    path = Path(out) / "report.html"
    try:
        page = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>llampc reproduce</title>"
                f"<style>{_CSS}</style></head><body>\n<h1>LLA-MPC reproduction</h1>\n</body></html>")
    return atomic_write_bytes(path, with_highfidelity_section(page, out).encode("utf-8"))
