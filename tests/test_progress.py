"""The progress reporter: a redrawn bar on a terminal, whole lines anywhere else, both with the
percentage and an ETA; cheap to update, silent when turned off."""

import io
import re
import time

from llampc.progress import progress


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _percentages(text):
    return [int(m) for m in re.findall(r"(\d+)%", text)]


def test_off_a_terminal_lines_at_each_tenth_and_at_the_end():
    out = io.StringIO()
    t0 = time.monotonic()
    with progress(30, "work", unit="items", file=out, interval=0.3) as bar:
        for _ in range(30):
            time.sleep(0.04)
            bar.update(1)
    elapsed = time.monotonic() - t0
    text = out.getvalue()
    lines = text.splitlines()
    assert "\r" not in text and text.endswith("\n")
    assert lines[0].startswith("work:   0% 0/30 items [00:00 elapsed, ETA ?]")
    assert lines[-1].startswith("work: 100% 30/30 items") and "ETA 00:00" in lines[-1]
    pct = _percentages(text)
    assert pct == sorted(pct) and {p // 10 for p in pct} == set(range(11))   # every tenth shown
    assert len(lines) <= 11 + elapsed / 0.3 + 1                              # and not much more


def test_off_a_terminal_a_line_every_interval_between_tenths():
    out = io.StringIO()
    t0 = time.monotonic()
    with progress(1000, "slow", file=out, interval=0.25) as bar:
        for _ in range(50):                                   # 5 % in about 1 s: no tenth reached
            time.sleep(0.02)
            bar.update(1)
    elapsed = time.monotonic() - t0
    lines = out.getvalue().splitlines()
    assert 3 <= len(lines) <= 2 + elapsed / 0.25 and all(p < 10 for p in _percentages(out.getvalue()))


def test_on_a_terminal_one_redrawn_bar():
    out = _Terminal()
    with progress(200, "race", file=out) as bar:
        for _ in range(200):
            bar.update(1)
    text = out.getvalue()
    assert text.startswith("\r") and text.endswith("\n") and text.count("\n") == 1
    assert "race: 100%|" in text and "ETA" in text


def test_the_status_text_is_asked_for_only_when_drawn():
    calls = []

    def status():
        calls.append(1)
        return f"{len(calls)} draws"

    for out in (io.StringIO(), _Terminal()):
        calls.clear()
        with progress(100_000, "fast", status=status, file=out) as bar:
            for _ in range(100_000):
                bar.update(1)
        assert 2 <= len(calls) < 100 and f"{len(calls)} draws" in out.getvalue()


def test_disabled_or_empty_work_shows_nothing():
    for kw in ({"total": 10, "enabled": False}, {"total": 0}):
        for out in (io.StringIO(), _Terminal()):
            with progress(desc="x", file=out, **kw) as bar:
                bar.update(5)
            assert out.getvalue() == ""
