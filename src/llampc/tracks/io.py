"""Reading tracks from CSV files and by built-in name.

Two formats, told apart by the header (or, without a header, by the number of columns):

* borders (ETHZ, Liniger's MPCC data): ``x_center,y_center,x_inner,y_inner,x_outer,y_outer`` [m];
* widths (TUM / F1TENTH): ``x,y,w_right,w_left`` [m] (TUM writes ``# x_m,y_m,w_tr_right_m,w_tr_left_m``);
  the header is optional and may be a ``#`` comment; without a header the column order is
  ``x, y, w_right, w_left``.

Every problem raises :class:`~llampc.errors.TrackError` with one line that names the file.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..errors import TrackError
from .track import Track

_BORDER_COLS = ("x_center", "y_center", "x_inner", "y_inner", "x_outer", "y_outer")


def _norm(name: str) -> str:
    return re.sub(r"[^a-z]", "", name.lower())


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _widths_columns(header: list[str], where: str) -> tuple[int, int, int, int]:
    """Column indices ``(x, y, w_right, w_left)`` from a widths-format header."""
    names = [_norm(h) for h in header]
    def find(pred, what):
        hits = [i for i, n in enumerate(names) if pred(n)]
        if len(hits) != 1:
            raise TrackError(f"{where}: wrong columns {','.join(header)}: need exactly one {what} column "
                             "(x,y,w_right,w_left or x_center,y_center,x_inner,y_inner,x_outer,y_outer)")
        return hits[0]
    ix = find(lambda n: n in ("x", "xm", "xcenter", "xcentre"), "x")
    iy = find(lambda n: n in ("y", "ym", "ycenter", "ycentre"), "y")
    ir = find(lambda n: n.startswith("w") and "right" in n, "w_right")
    il = find(lambda n: n.startswith("w") and "left" in n, "w_left")
    return ix, iy, ir, il


def read_track_csv(path, name: str | None = None) -> Track:
    """Read a track CSV file in either format (see the module docstring) -> :class:`Track`.

    The track is named ``name`` or the file stem."""
    path = Path(path)
    where = str(path)
    header, rows = _split_rows(_read_text(path, where), where)
    ncol = len(header) if header is not None else len(rows[0][1])
    if header is None and ncol < 2:
        raise TrackError(f"{where}: not a CSV file (line {rows[0][0]} has no comma-separated columns)")
    data = _parse_numbers(rows, ncol, where)
    return _build_track(data, header, name or path.stem, where)


def _read_text(path: Path, where: str) -> str:
    """The file's text (UTF-8, an optional BOM dropped); a missing, unreadable or binary file raises."""
    if not path.exists():
        raise TrackError(f"{where}: file not found")
    if path.is_dir():
        raise TrackError(f"{where}: is a directory, not a track CSV file")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError:
        raise TrackError(f"{where}: not a CSV text file (binary or not UTF-8)") from None
    except OSError as e:
        raise TrackError(f"{where}: cannot read ({e.strerror})") from None
    if "\x00" in text:
        raise TrackError(f"{where}: not a CSV text file (binary data)")
    return text


def _split_rows(text: str, where: str) -> tuple[list[str] | None, list[tuple[int, list[str]]]]:
    """``(header or None, [(line number, tokens), ...])`` of the non-blank lines.

    The header is the first line before any data row that is not all numbers (or a ``#`` comment
    of at least 4 names); other comment lines are skipped."""
    lines = [(k + 1, ln.strip()) for k, ln in enumerate(text.splitlines())]
    lines = [(k, ln) for k, ln in lines if ln]
    if not lines:
        raise TrackError(f"{where}: empty file")
    header: list[str] | None = None
    rows: list[tuple[int, list[str]]] = []
    for k, ln in lines:
        if ln.startswith("#"):
            toks = [t.strip() for t in ln.lstrip("#").split(",")]
            if header is None and not rows and len(toks) >= 4 and not any(_is_number(t) for t in toks):
                header = toks
            continue
        toks = [t.strip() for t in ln.split(",")]
        if header is None and not rows and not all(_is_number(t) for t in toks):
            if len(toks) < 2:
                raise TrackError(f"{where}: not a CSV file (line {k} has no comma-separated columns)")
            header = toks
            continue
        rows.append((k, toks))
    if not rows:
        raise TrackError(f"{where}: empty file (no data rows)")
    return header, rows


def _parse_numbers(rows: list[tuple[int, list[str]]], ncol: int, where: str) -> np.ndarray:
    """The data rows as a finite ``(rows, ncol)`` array; the first bad cell raises, naming its line."""
    data = np.empty((len(rows), ncol))
    for r, (k, toks) in enumerate(rows):
        if len(toks) != ncol:
            raise TrackError(f"{where}: line {k} has {len(toks)} columns, expected {ncol}")
        for c, tok in enumerate(toks):
            try:
                data[r, c] = float(tok)
            except ValueError:
                raise TrackError(f"{where}: line {k}, column {c + 1}: cannot parse {tok[:30]!r} as a number") from None
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise TrackError(f"{where}: line {rows[r][0]}, column {c + 1}: {rows[r][1][c]!r} is not finite (NaN or inf)")
    return data


def _build_track(data: np.ndarray, header: list[str] | None, name: str, where: str) -> Track:
    """The :class:`Track` of the parsed columns: by header names, else by the number of columns."""
    if header is not None:
        names = [_norm(h) for h in header]
        if all(_norm(c) in names for c in _BORDER_COLS):
            d = data[:, [names.index(_norm(c)) for c in _BORDER_COLS]]
            return Track.from_borders(d[:, 0:2], d[:, 2:4], d[:, 4:6], name, where=where)
        ix, iy, ir, il = _widths_columns(header, where)
        return Track.from_widths(data[:, [ix, iy]], data[:, ir], data[:, il], name, where=where)
    ncol = data.shape[1]
    if ncol == 6:
        return Track.from_borders(data[:, 0:2], data[:, 2:4], data[:, 4:6], name, where=where)
    if ncol == 4:
        return Track.from_widths(data[:, 0:2], data[:, 2], data[:, 3], name, where=where)
    raise TrackError(f"{where}: wrong columns: {ncol} columns without a header; expected 4 "
                     "(x,y,w_right,w_left) or 6 (x_center,y_center,x_inner,y_inner,x_outer,y_outer)")


def write_track_csv(track: Track, path) -> Path:
    """Write ``track`` as ``x,y,w_right,w_left`` (with that header) to ``path``; returns the path."""
    path = Path(path)
    data = np.column_stack([track.centre, track.w_right, track.w_left])
    np.savetxt(path, data, delimiter=",", header="x,y,w_right,w_left", comments="", fmt="%.17g")
    return path


SHARED_ENV = "LLAMPC_SHARED"
"""Environment variable naming the shared data folder (see :func:`shared_dir`)."""
PAPER_TRACKS = ("ethz", "ethzmobil")
"""The paper's tracks: their CSV files are not shipped with the package (see :func:`shared_dir`)."""


def shared_dir() -> Path | None:
    """The shared data folder (the paper's tracks as ``tracks/ethz.csv``, ``tracks/ethzmobil.csv``),
    which is never shipped with the package; ``None`` when there is none.

    ``$LLAMPC_SHARED`` when that environment variable is set (returned as given: callers check the
    files they need); else, in a source checkout (editable install: this file is
    ``<repo>/src/llampc/tracks/io.py``), the ``shared/`` folder beside the repository when it
    exists. An installed package has no such folder."""
    env = os.environ.get(SHARED_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    parents = Path(__file__).resolve().parents
    if len(parents) > 3 and parents[2].name == "src" and (parents[3] / "pyproject.toml").is_file():
        beside = parents[3].parent / "shared"
        if beside.is_dir():
            return beside
    return None


def shared_file(*parts: str) -> Path | None:
    """``shared_dir() / parts`` when that file exists, else ``None``."""
    root = shared_dir()
    path = None if root is None else root.joinpath(*parts)
    return path if path is not None and path.is_file() else None


def _paper_track_missing(name: str) -> TrackError:
    root = shared_dir()
    where = "no shared data folder" if root is None else f"{root} has no tracks/{name}.csv"
    return TrackError(f"track {name!r} is a paper track whose data is not shipped ({where}); pass the CSV "
                      f"file: --track path/to/{name}.csv, or set {SHARED_ENV}=<folder containing tracks/{name}.csv>")


def load_track(name_or_path) -> Track:
    """A built-in track by name (see :func:`list_tracks`) or a track CSV file by path.

    A bare name that is not built in is also looked up as ``tracks/<name>.csv``, then
    ``tracks/tum/<name>.csv`` (the full-size TUM circuits), in the shared data folder
    (:func:`shared_dir`): ``load_track("ethz")`` for the paper's tracks (:data:`PAPER_TRACKS`),
    which raise a :class:`TrackError` saying how to pass the file when it is not there."""
    from .builtin import builtin_track, list_tracks

    if isinstance(name_or_path, Track):
        return name_or_path
    text = os.fspath(name_or_path)
    if text in list_tracks():
        return builtin_track(text)
    if re.fullmatch(r"[A-Za-z0-9_-]+", text):
        found = shared_file("tracks", f"{text}.csv") or shared_file("tracks", "tum", f"{text}.csv")
        if found is not None:
            return read_track_csv(found)
        if text in PAPER_TRACKS and not Path(text).exists():
            raise _paper_track_missing(text)
    looks_like_path = isinstance(name_or_path, Path) or any(ch in text for ch in "/\\.") or Path(text).exists()
    if looks_like_path:
        return read_track_csv(text)
    from ..settings import suggest
    raise TrackError(f"unknown track {text!r}: not a built-in ({', '.join(list_tracks())}) "
                     f"and not a file path{suggest(text, list_tracks())}")
