"""Shared fixtures. Track data of the paper lives in ``../shared/tracks`` (never copied here).

In CI (``CI=true``) a missing ``../shared`` is an error, not a skip."""

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("LLAMPC_SHARED", ROOT.parent / "shared"))


def shared_path(*parts) -> Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        if os.environ.get("CI", "").lower() == "true":
            raise FileNotFoundError(f"CI needs {p} (the shared/ folder beside the repository)")
        pytest.skip(f"{p} not available")
    return p


@pytest.fixture
def ethz_csv() -> Path:
    return shared_path("tracks", "ethz.csv")


@pytest.fixture
def ethzmobil_csv() -> Path:
    return shared_path("tracks", "ethzmobil.csv")


@pytest.fixture
def shared():
    """``shared(*parts) -> Path`` inside ``../shared`` (an error in CI when missing, else a skip)."""
    return shared_path
