"""Shared fixtures. Track data of the paper lives in the shared data folder (``$LLAMPC_SHARED``, else
``../shared`` beside the checkout: :func:`llampc.tracks.shared_dir`), never copied here.

In CI (``CI=true``) a missing shared file is an error, not a skip. Property tests (hypothesis) draw
their examples deterministically, so the same suite runs the same examples on every machine."""

import os
from pathlib import Path

import pytest
from hypothesis import settings as hypothesis_settings

from llampc.tracks import SHARED_ENV, shared_dir

SHARED = shared_dir()

hypothesis_settings.register_profile("llampc", derandomize=True)
hypothesis_settings.load_profile("llampc")


def shared_path(*parts) -> Path:
    p = None if SHARED is None else SHARED.joinpath(*parts)
    if p is None or not p.exists():
        what = p if p is not None else f"the shared data folder (set {SHARED_ENV} or put shared/ beside the repository)"
        if os.environ.get("CI", "").lower() == "true":
            raise FileNotFoundError(f"CI needs {what}")
        pytest.skip(f"{what} not available")
    return p


@pytest.fixture
def ethz_csv() -> Path:
    return shared_path("tracks", "ethz.csv")


@pytest.fixture
def ethzmobil_csv() -> Path:
    return shared_path("tracks", "ethzmobil.csv")


@pytest.fixture
def shared():
    """``shared(*parts) -> Path`` inside the shared data folder (an error in CI when missing, else a skip)."""
    return shared_path
