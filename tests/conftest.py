from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_FIXTURES = REPO.parent / "shared" / "fixtures"
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(scope="session")
def shared_fixtures() -> Path:
    if not SHARED_FIXTURES.is_dir():
        pytest.skip(f"real fixtures not found at {SHARED_FIXTURES} (../shared beside the repo)")
    return SHARED_FIXTURES


@pytest.fixture(scope="session")
def builtin_library(tmp_path_factory) -> Path:
    """The bundled CC0 library, indexed once per test session."""
    from hdri.library import index_library

    out = tmp_path_factory.mktemp("builtin_library")
    index_library([], out, builtin=True, progress=False)
    return out
