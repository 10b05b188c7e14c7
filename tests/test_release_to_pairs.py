"""A NeRSemble-Scan release is a scan library: `datagen pairs scans` renders pairs from it unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.cli import main as datagen_main
from datagen.pairs.manifest import verify
from manifests import read_table
from manifests.imageio import read_png, srgb_decode
from nersemble_scan.cli import main as nersemble_main

pytestmark = [pytest.mark.mitsuba, pytest.mark.slow]


def test_pairs_render_from_a_built_release(builtin_library, tmp_path):
    """Plumbing at a small size (no figure is calibrated here): a 48 px capture of two participants (uniform light),
    built by the engine's spawned pool without a light fit (the fits' figures are test_nersemble_release.py's and
    test_nersemble_specular.py's), then rendered into pairs by `datagen pairs scans`."""
    assert nersemble_main(["-q", "synth", "--out", str(tmp_path / "capture"), "--subjects", "2", "--height", "48",
                           "--texture-size", "32", "--spp", "1", "--lightings", "uniform"]) == 0
    assert nersemble_main(
        ["-q", "build", "--nersemble", str(tmp_path / "capture"), "--geometry", str(tmp_path / "capture" / "geometry"),
         "--out", str(tmp_path / "release"), "--workers", "2", "--texture-size", "32", "--light-fit", "none"]
    ) == 0  # --workers 2: the engine's spawned pool
    assert nersemble_main(["-q", "verify", str(tmp_path / "release")]) == 0
    args = ["-q", "pairs", "scans", "--scans", str(tmp_path / "release"), "--hdri", str(builtin_library),
            "--out", str(tmp_path / "pairs"), "--per-scan", "2", "--resolution", "64", "--spp", "4", "--no-progress",
            "--eval-subject-fraction", "0", "--denoise", "none"]
    assert datagen_main(args) == 0
    rows = read_table(tmp_path / "pairs" / "manifest.parquet").to_pylist()
    assert len(rows) == 4 and verify(tmp_path / "pairs") == []
    for r in rows:
        mask = read_png(tmp_path / "pairs" / r["mask_path"]) > 0.5
        albedo = srgb_decode(read_png(tmp_path / "pairs" / r["albedo_path"]))
        assert mask.mean() > 0.1  # the release's skin mask reaches the aligned frame
        assert 0.01 < float(np.median(albedo[mask])) < 0.95  # a plausible recovered skin albedo (dark skin ~0.05)
