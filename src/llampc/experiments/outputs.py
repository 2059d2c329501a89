"""Writing results atomically: a file is either complete or absent, never half-written, and a run
folder is replaced as a whole (:func:`replacing_folder`). :func:`check_output` checks an output
path before the work that fills it starts."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..errors import LlampcInputError
from ..fileio import atomic_write, atomic_write_bytes, atomic_write_text  # noqa: F401 (re-exported)
from .plots import PLOT_FILES

RUN_FILES = ("summary.json", "trace.csv") + PLOT_FILES
"""The files of a run folder: an existing folder holding anything else is never replaced."""

FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
"""File types a figure may be written as."""


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_json(path, obj) -> Path:
    """JSON with NaN/inf written as ``null`` (valid JSON), atomically."""
    return atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")


def write_csv(path, columns: dict[str, np.ndarray]) -> Path:
    """A CSV with one column per dict entry (equal lengths), atomically."""
    names = list(columns)
    n = len(next(iter(columns.values()))) if columns else 0
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    cols = [np.asarray(columns[k]) for k in names]
    for i in range(n):
        row = []
        for c in cols:
            v = c[i]
            if isinstance(v, (float, np.floating)):
                row.append(repr(float(v)) if math.isfinite(v) else "nan")
            elif isinstance(v, (bool, np.bool_)):
                row.append(int(v))
            else:
                row.append(v)
        w.writerow(row)
    return atomic_write_text(path, buf.getvalue())


def read_csv(path) -> dict[str, np.ndarray]:
    """Read a CSV written by :func:`write_csv` (numeric columns as float arrays)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    names, data = rows[0], rows[1:]
    out = {}
    for j, name in enumerate(names):
        col = [r[j] for r in data]
        try:
            out[name] = np.array([float(v) for v in col])
        except ValueError:
            out[name] = np.array(col)
    return out


# -- output paths ------------------------------------------------------------------------------
def check_output(path, *, figure_name: str | None = None, option: str = "--out") -> Path:
    """Check an output path before the long work that fills it; return the path that will be written.

    ``figure_name=None``: ``path`` is a run folder (see :func:`replacing_folder`): it must be new,
    empty or a previous run's folder (only :data:`RUN_FILES`). Otherwise ``path`` is a figure file
    ending in one of :data:`FIGURE_SUFFIXES`, or an existing folder, then ``path/figure_name``.
    Missing parent folders are created. Raises :class:`LlampcInputError` (one line) on any problem.
    """
    path = Path(path)
    where = f"{option} {path}"
    if figure_name is not None and path.is_dir():
        path = path / figure_name
    if figure_name is not None:
        if path.suffix.lower() not in FIGURE_SUFFIXES:
            kind = f"unsupported file type {path.suffix!r}" if path.suffix else "no file type"
            raise LlampcInputError(f"{where}: {kind}: give a file name ending in "
                                   f"{', '.join(FIGURE_SUFFIXES)} or an existing folder")
        if path.exists() and not path.is_file():
            raise LlampcInputError(f"{where}: exists and is not a file")
    else:
        _check_run_folder(path, where)
    _check_writable_folder(path.parent, where)
    return path


def _check_run_folder(path: Path, where: str) -> None:
    if path.exists() and not path.is_dir():
        raise LlampcInputError(f"{where}: exists and is not a folder")
    if not path.exists():
        return
    if Path.cwd().resolve().is_relative_to(path.resolve()):
        raise LlampcInputError(f"{where}: is the current folder or holds it; choose a run folder inside it")
    foreign = sorted(p.name for p in path.iterdir()
                     if p.name not in RUN_FILES and not _is_leftover(p.name))
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise LlampcInputError(f"{where}: holds files that are not a run's outputs ({shown}); a run "
                               f"folder is replaced as a whole, so choose a new or empty folder")


def _is_leftover(name: str) -> bool:
    """A temporary file of an interrupted :func:`atomic_write` (``.NAME.XXXX.tmp``)."""
    return name.startswith(".") and name.endswith(".tmp")


def _check_writable_folder(folder: Path, where: str) -> None:
    """Create ``folder`` (and its parents) if missing and make sure a file can be made in it."""
    for p in (folder, *folder.parents):
        if p.exists():
            if not p.is_dir():
                raise LlampcInputError(f"{where}: {p} is a file, not a folder")
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
        os.rmdir(tempfile.mkdtemp(prefix=".llampc-probe-", dir=folder))
    except OSError as e:
        raise LlampcInputError(f"{where}: cannot write into {folder}: {e.strerror or e}") from None


# -- run folders -------------------------------------------------------------------------------
@contextlib.contextmanager
def replacing_folder(out):
    """``with replacing_folder(out) as tmp:`` write a run's files into ``tmp``, a new sibling folder
    of ``out``; on success ``tmp`` replaces ``out`` as a whole, so ``out`` holds that run's files
    only. Until then (and on any error or Ctrl-C, which remove ``tmp``) ``out`` stays as it was.

    An existing ``out`` holding files other than :data:`RUN_FILES` is refused
    (:class:`LlampcInputError`), never deleted.
    """
    out = Path(out)
    _check_run_folder(out, str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; give the usual folder mode
        _swap_in(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _swap_in(new: Path, out: Path) -> None:
    """Put folder ``new`` at ``out``: rename a previous ``out`` aside, rename ``new`` onto ``out``,
    then delete the previous one. If the second rename fails the previous ``out`` is put back."""
    if not out.exists():
        os.replace(new, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
    os.replace(out, old / out.name)
    try:
        os.replace(new, out)
    except BaseException:
        os.replace(old / out.name, out)
        old.rmdir()
        raise
    shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
