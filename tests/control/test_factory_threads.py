"""The bank kernel's thread count from $LLAMPC_BANK_THREADS (set by the sweep's worker processes)."""

import pytest

from llampc.control.factory import BANK_THREADS_ENV, bank_threads_from_env
from llampc.errors import ConfigError
from llampc.experiments.sweep import _worker_init, worker_bank_threads


def test_unset_means_the_lookback_default(monkeypatch):
    monkeypatch.delenv(BANK_THREADS_ENV, raising=False)
    assert bank_threads_from_env() is None


def test_value_and_bad_values(monkeypatch):
    monkeypatch.setenv(BANK_THREADS_ENV, "1")
    assert bank_threads_from_env() == 1
    for bad in ("0", "-2", "two"):
        monkeypatch.setenv(BANK_THREADS_ENV, bad)
        with pytest.raises(ConfigError, match=BANK_THREADS_ENV):
            bank_threads_from_env()


def test_sweep_workers_share_the_cores(monkeypatch):
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1})
    assert worker_bank_threads(1) == 2 and worker_bank_threads(2) == 1 and worker_bank_threads(8) == 1
    monkeypatch.delenv(BANK_THREADS_ENV, raising=False)
    monkeypatch.setattr("signal.signal", lambda *a: None)
    import os

    try:
        _worker_init(1)
        assert bank_threads_from_env() == 1
    finally:
        os.environ.pop(BANK_THREADS_ENV, None)


def test_controller_built_with_the_env_thread_count(monkeypatch):
    from llampc.control.factory import build_controller
    from llampc.experiments.runner import RaceSettings
    from llampc.planning import plan_track
    from llampc.tracks import DEFAULT_TRACK, load_track

    track = load_track(DEFAULT_TRACK)
    raceline, library = plan_track(track)
    settings = RaceSettings(controller="lla", bank_size=50)
    monkeypatch.setenv(BANK_THREADS_ENV, "1")
    assert build_controller(settings, {}, track, raceline, library).lookback.settings.threads == 1
    # an explicit [lookback] threads wins
    ctrl = build_controller(settings, {"lookback": {"threads": 2}}, track, raceline, library)
    assert ctrl.lookback.settings.threads == 2
