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


@pytest.fixture(scope="session")
def nersemble_two(tmp_path_factory) -> Path:
    """Two tiny synthetic NeRSemble participants (48 px views, 32² texture), written once per test session for
    test_leftovers.py, test_slurm_script.py and test_nersemble_release.py's sharded build. Read-only: a test that
    changes it works on a copy."""
    from nersemble_scan.synth import SynthConfig, write_fixture

    root = tmp_path_factory.mktemp("nersemble_two") / "root"
    write_fixture(root, SynthConfig(subjects=2, image_height_px=48, texture_size_px=32, mesh_resolution=24, spp=1))
    return root


@pytest.fixture(scope="session")
def nersemble_skin96(tmp_path_factory) -> Path:
    """One synthetic NeRSemble participant with the skin material under sunrise (96 px views, 64² texture, mesh 48,
    4 spp), written once per test session for the env-fit option, prefilter and sun-ray tests. Read-only."""
    from nersemble_scan.synth import SynthConfig, write_fixture

    root = tmp_path_factory.mktemp("nersemble_skin96") / "fx"
    write_fixture(root, SynthConfig(subjects=1, image_height_px=96, texture_size_px=64, mesh_resolution=48, spp=4,
                                    lightings=("sunrise",), material="skin"))  # fmt: skip
    return root
