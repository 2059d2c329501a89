"""Progress of long work (a race, a sweep) on stderr, built on tqdm: the package's one reporter.

``with progress(total, "race") as bar: bar.update(n)``. On a terminal it redraws one line; anywhere
else (a CI log, ``nohup``, a pipe) it prints plain newline-terminated lines: one at the start, one
at each further tenth of the work or after ``LINE_INTERVAL_S`` seconds, and one at the end. Both
show the percentage, the elapsed time and an ETA, and optionally a status text of the caller.
``update`` is cheap when nothing is drawn (a counter and a comparison; see benchmarks/README.md),
so a control loop may call it every step.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Callable, Iterator

from tqdm import tqdm

TERMINAL_INTERVAL_S = 0.2
"""Least time between two redraws of the bar on a terminal [s]."""
LINE_INTERVAL_S = 30.0
"""Longest time between two lines off a terminal [s] (a line also comes at each tenth of the work)."""
_LINE_CHECK_S = 1.0  # off a terminal, an update looks whether a line is due at most this often [s]


class _Bar(tqdm):
    """tqdm with a status text taken from a callback only when the bar is drawn."""

    monitor_interval = 0  # no monitor thread beside a control loop

    def __init__(self, *args, status: Callable[[], str] | None = None, **kwargs):
        self._status = status
        super().__init__(*args, **kwargs)

    def _refresh_status(self) -> None:
        if self._status is not None:
            self.set_postfix_str(self._status(), refresh=False)

    def display(self, msg=None, pos=None):
        if msg is None:
            self._refresh_status()
        return super().display(msg, pos)


class _LineBar(_Bar):
    """Off a terminal: whole lines, at each tenth of the work, every ``interval`` s, and at the end."""

    def __init__(self, *args, interval: float = LINE_INTERVAL_S, **kwargs):
        self._interval, self._tenth, self._last_line, self._last_n = interval, -1, None, None
        super().__init__(*args, leave=False, mininterval=min(_LINE_CHECK_S, interval / 10), **kwargs)

    def _write_line(self) -> None:
        self._refresh_status()
        d = self.format_dict
        d["ncols"] = None
        self.fp.write(self.format_meter(**d) + "\n")
        self.fp.flush()
        self._last_n = self.n

    def display(self, msg=None, pos=None):
        if msg is not None:  # tqdm clearing its line: nothing to clear in a log
            return False
        now = self._time()
        tenth = int(10 * self.n / self.total) if self.total else 0
        if tenth > self._tenth or self._last_line is None or now - self._last_line >= self._interval:
            self._tenth, self._last_line = tenth, now
            self._write_line()
        return True

    def close(self):
        if not self.disable and self.n != self._last_n:  # the end, unless the last line showed it
            self._write_line()
        super().close()


def _terminal_size(stream) -> tuple[int, int]:
    """Columns and rows of the terminal ``stream`` is, 80 x 24 where it reports none (e.g. ``script``)."""
    try:
        cols, rows = os.get_terminal_size(stream.fileno())
    except (AttributeError, ValueError, OSError):
        cols = rows = 0
    return cols if cols > 0 else 80, rows if rows > 0 else 24


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class Reporter:
    """What :func:`progress` yields: ``update(n=1)`` adds ``n`` units of work done."""

    __slots__ = ("update",)

    def __init__(self, bar: tqdm):
        self.update = bar.update  # tqdm's own method: no extra call per update


@contextmanager
def progress(total: float, desc: str = "", *, unit: str = "", status: Callable[[], str] | None = None,
             enabled: bool = True, file=None, interval: float = LINE_INTERVAL_S) -> Iterator[Reporter]:
    """A progress reporter for ``total`` units of work (nothing is shown when ``total <= 0``).

    ``unit`` (e.g. ``"runs"``) shows the counts ``n/total unit``; without it only the percentage.
    ``status() -> str`` (optional) is called only when a line is drawn, for a short text after the
    figures (e.g. the race's lap and speed). ``file``: default ``sys.stderr``; off a terminal,
    ``interval`` is the longest time between lines [s]. ``enabled=False``: nothing is shown.
    """
    file = sys.stderr if file is None else file
    counts = "{n_fmt}/{total_fmt} " + unit + " " if unit else ""
    fmt = "{desc}: {percentage:3.0f}%" + "{bar_part} " + counts + "[{elapsed} elapsed, ETA {remaining}]{postfix}"
    kw = dict(total=total, desc=desc, file=file, status=status, disable=not (enabled and total > 0))
    if _is_terminal(file):
        cols, rows = _terminal_size(file)
        bar = _Bar(bar_format=fmt.replace("{bar_part}", "|{bar}|"), mininterval=TERMINAL_INTERVAL_S,
                   ncols=cols, nrows=rows, **kw)
    else:
        bar = _LineBar(bar_format=fmt.replace("{bar_part}", ""), interval=interval, **kw)
    try:
        yield Reporter(bar)
    finally:
        bar.close()
