"""Planning fixtures: each real track is planned once per session (a private cache folder)."""

import os

import pytest

from llampc.planning import plan_track
from llampc.tracks import load_track


@pytest.fixture(scope="session")
def planned(tmp_path_factory):
    """``planned(path) -> (track, raceline, library)``, memoised for the session."""
    folder = str(tmp_path_factory.mktemp("planning-cache"))
    memo = {}

    def get(path):
        key = str(path)
        if key not in memo:
            old = os.environ.get("LLAMPC_CACHE_DIR")
            os.environ["LLAMPC_CACHE_DIR"] = folder
            try:
                track = load_track(path)
                memo[key] = (track, *plan_track(track))
            finally:
                if old is None:
                    os.environ.pop("LLAMPC_CACHE_DIR", None)
                else:
                    os.environ["LLAMPC_CACHE_DIR"] = old
        return memo[key]

    return get
