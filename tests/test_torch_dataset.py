"""manifests.torch: PairDataset reads what the files hold, colour modes, splits, sha256 checks, DataLoader
workers, and the source-mixing sampler's ratio and determinism."""

from __future__ import annotations

import math
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
import pytest
import torch
from torch.utils.data import DataLoader

from datagen.jobs import JobConfig
from datagen.pairs.manifest import SCHEMA
from datagen.pairs.plan import PlanConfig, Subject, scan_view_name
from datagen.pairs.run import generate
from manifests import ManifestError, read_table, write_table
from manifests.imageio import write_png
from manifests.torch import ManifestSource, PairDataset, SourceMixSampler

VIEWS = tuple((scan_view_name(p, y), float(p), float(y)) for p in (-20, 20) for y in (-40, 0, 40))


def _generate(lib: Path, out: Path, subjects: list[str], seed: int, linear: bool) -> Path:
    cfg = PlanConfig(source="analytic", hdri_library=str(lib), seed=seed, per_view=1, renderer="closed-form", spp=0,
                     resolution_px=32, eval_subjects=("sphere001",))
    generate([Subject(s, VIEWS) for s in subjects], cfg, {"hdri_library": str(lib), "linear": linear}, out,
             JobConfig(progress=False))
    return out


@pytest.fixture(scope="module")
def sets(builtin_library, tmp_path_factory) -> dict[str, Path]:
    """a: 12 analytic samples (6 train, 6 eval) with linear EXRs; b: 6 more (train), relabelled as OLAT."""
    root = tmp_path_factory.mktemp("torch_sets")
    a = _generate(builtin_library, root / "a", ["sphere000", "sphere001"], seed=0, linear=True)
    b = _generate(builtin_library, root / "b", ["sphere100"], seed=1, linear=False)
    rows = read_table(b / "manifest.parquet").to_pylist()
    for r in rows:
        r["source"], r["source_index"] = "olat", 1
    write_table(b / "manifest.olat.parquet", rows, kind="pairs", schema_version=1, schema=SCHEMA)
    return {"a": a, "b": b, "b_olat": b / "manifest.olat.parquet"}


def _srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decoding, written out (independent of colour-science)."""
    v = v.astype(np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def _png(path: Path) -> np.ndarray:
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64) / 255.0
    return arr[..., ::-1] if arr.ndim == 3 else arr


def _exr(path: Path) -> np.ndarray:
    with OpenEXR.File(str(path)) as f:
        return np.asarray(f.channels()["RGB"].pixels, np.float64)


def _chw(a: np.ndarray) -> np.ndarray:
    return a.transpose(2, 0, 1)


def test_items_hold_what_the_files_hold(sets):
    root = sets["a"]
    rows = [r for r in read_table(root / "manifest.parquet").to_pylist() if r["split"] == "train"]
    ds_png = PairDataset(root, split="train", prefer_exr=False)
    ds_exr = PairDataset(root / "manifest.parquet", split="train")  # linear default: the EXRs
    assert [ds_png[i]["sample_id"] for i in range(len(ds_png))] == [r["sample_id"] for r in rows]
    for i in (0, len(rows) - 1):
        r, s, e = rows[i], ds_png[i], ds_exr[i]
        assert s["image"].dtype == torch.float32 and s["image"].shape == (3, 32, 32)
        assert s["mask"].shape == (1, 32, 32)
        np.testing.assert_allclose(s["image"].numpy(), _chw(_srgb_to_linear(_png(root / r["image_path"]))), atol=1e-6)
        np.testing.assert_allclose(s["albedo"].numpy(), _chw(_srgb_to_linear(_png(root / r["albedo_path"]))), atol=1e-6)
        np.testing.assert_array_equal(s["mask"].numpy()[0], _png(root / r["mask_path"]).astype(np.float32))
        np.testing.assert_array_equal(e["image"].numpy(), _chw(_exr(root / r["image_exr_path"])).astype(np.float32))
        np.testing.assert_array_equal(e["albedo"].numpy(), _chw(_exr(root / r["albedo_exr_path"])).astype(np.float32))
        assert s["source_index"].dtype == torch.int64 and int(s["source_index"]) == 0
        assert (s["split"], s["source"]) == ("train", "analytic")
        assert 0.2 < float(s["mask"].mean()) < 0.9  # a sphere, neither empty nor full


def test_srgb_and_linear_modes_and_transform(sets):
    root = sets["a"]
    rows = [r for r in read_table(root / "manifest.parquet").to_pylist() if r["split"] == "eval"]
    srgb = PairDataset(root, split="eval", colour="srgb")
    lin_png = PairDataset(root, split="eval", prefer_exr=False)
    lin_exr = PairDataset(root, split="eval")
    s, lp, le = srgb[2], lin_png[2], lin_exr[2]
    np.testing.assert_array_equal(s["albedo"].numpy(), _chw(_png(root / rows[2]["albedo_path"])).astype(np.float32))
    np.testing.assert_allclose(lp["albedo"].numpy(), _srgb_to_linear(s["albedo"].numpy()), atol=1e-6)
    assert float((s["albedo"] - lp["albedo"]).abs().max()) > 0.05  # the modes really differ
    # EXR vs decoded 8-bit PNG: equal up to sRGB quantisation (slope of the decoding <= 2.28 / 255 / 2) where the
    # PNG does not clip (a bright HDRI draw can push radiance above 1: the EXR keeps it, the PNG stores 1)
    unclipped = le["image"] <= 1.0
    diff = (le["image"] - lp["image"]).abs()[unclipped]
    assert unclipped.float().mean() > 0.5
    assert float(diff.max()) < 2.28 * 0.5 / 255 + 1e-6 and float(diff.max()) > 0.0
    assert torch.all(lp["image"][~unclipped] == 1.0)  # clipped, not wrapped
    flipped = PairDataset(root, split="eval", colour="srgb", transform=_hflip)[2]
    assert torch.equal(flipped["albedo"], s["albedo"].flip(-1)) and torch.equal(flipped["mask"], s["mask"].flip(-1))


def _hflip(sample: dict) -> dict:
    return {**sample, **{k: sample[k].flip(-1) for k in ("image", "albedo", "mask")}}


def test_split_filtering(sets):
    rows = read_table(sets["a"] / "manifest.parquet").to_pylist()
    by_split = {sp: [r["sample_id"] for r in rows if r["split"] == sp] for sp in ("train", "eval")}
    assert len(by_split["train"]) == 6 and len(by_split["eval"]) == 6
    for sp, ids in by_split.items():
        ds = PairDataset(sets["a"], split=sp)
        assert [rec.sample_id for rec in ds.records] == ids
        assert {ds[i]["split"] for i in range(len(ds))} == {sp}
    both = PairDataset(sets["a"], split=["train", "eval"])
    assert len(both) == len(PairDataset(sets["a"], split=None)) == 12
    assert {r.subject for r in PairDataset(sets["a"], split="eval").records} == {"sphere001"}
    with pytest.raises(ValueError, match="unknown split"):
        PairDataset(sets["a"], split="val")


def test_verify_catches_a_modified_file(sets, tmp_path):
    copy = tmp_path / "a"
    shutil.copytree(sets["a"], copy)
    ds_check = PairDataset(copy, split="train", colour="srgb", verify=True)
    original = ds_check[1]["albedo"].clone()
    target = Path(ds_check.records[1].file("albedo")[0])
    img = _png(target)
    img[10, 10] = 1.0 - img[10, 10]
    write_png(target, img, srgb=False)
    with pytest.raises(ManifestError, match=target.name):
        ds_check[1]
    ds_check[0]  # untouched samples still pass
    changed = PairDataset(copy, split="train", colour="srgb", verify=False)[1]["albedo"]
    assert not torch.equal(changed, original)  # without verify the modified content comes through


def _two_sources(sets) -> PairDataset:
    return PairDataset([sets["a"], sets["b_olat"]], split="train", colour="srgb")


def test_dataloader_with_two_workers_gives_the_same_batches(sets):
    ds = _two_sources(sets)
    clone = pickle.loads(pickle.dumps(ds))
    assert torch.equal(clone[3]["image"], ds[3]["image"])

    def batches(workers: int) -> list[dict]:
        sampler = SourceMixSampler(ds, p=0.5, seed=3, num_samples=10)
        return list(DataLoader(ds, batch_size=4, sampler=sampler, num_workers=workers))

    serial, parallel = batches(0), batches(2)
    assert len(serial) == len(parallel) == 3
    for x, y in zip(serial, parallel, strict=True):
        assert x["sample_id"] == y["sample_id"] and x["source"] == y["source"]
        for key in ("image", "albedo", "mask", "source_index"):
            assert torch.equal(x[key], y[key]), key
    assert {int(v) for b in serial for v in b["source_index"]} <= {0, 1}


def test_mixing_sampler_ratio_is_p_not_the_item_share(sets):
    ds = _two_sources(sets)
    src = ds.source_indices
    assert (src == 0).sum() == 6 and (src == 1).sum() == 6  # train rows: 6 of a, 6 of b
    ds = PairDataset([sets["a"], sets["b_olat"]], split=None, colour="srgb")  # 12 scan-side vs 6 olat
    src = ds.source_indices
    n_scan_items, n_olat_items = int((src == 0).sum()), int((src == 1).sum())
    assert (n_scan_items, n_olat_items) == (12, 6)
    n = 6000
    for p in (0.5, 0.3):
        draws = SourceMixSampler(ds, p=p, seed=11, num_samples=n).draws()
        k = int((src[draws] == 0).sum())
        assert abs(k - n * p) <= 4.0 * math.sqrt(n * p * (1 - p)), (p, k)  # the item share (2/3) would fail
        # within a source, items are uniform: every count within 5 sigma of its binomial mean
        for s, members in ((0, n_scan_items), (1, n_olat_items)):
            m = draws[src[draws] == s]
            counts = np.bincount(m, minlength=len(src))[src == s]
            q = 1.0 / members
            assert np.all(np.abs(counts - len(m) * q) <= 5.0 * math.sqrt(len(m) * q * (1 - q)))
    only_scan = SourceMixSampler(ds, p=1.0, seed=0, num_samples=200).draws()
    assert np.all(src[only_scan] == 0)


def test_sampler_is_deterministic_per_seed_and_epoch(sets):
    ds = _two_sources(sets)
    s = SourceMixSampler(ds, seed=5)
    e0 = list(s)
    assert list(SourceMixSampler(ds, seed=5)) == e0 and len(e0) == len(ds)
    s.set_epoch(1)
    e1 = list(s)
    assert e1 != e0
    s.set_epoch(0)
    assert list(s) == e0
    assert list(SourceMixSampler(ds, seed=6)) != e0
    g1, g2 = torch.Generator().manual_seed(42), torch.Generator().manual_seed(42)
    assert list(SourceMixSampler(ds, generator=g1)) == list(SourceMixSampler(ds, generator=g2))
    with pytest.raises(ValueError, match="exactly one"):
        SourceMixSampler(ds)


def test_source_override_matches_a_relabelled_manifest_and_filters(sets):
    relabelled = PairDataset([sets["a"], sets["b_olat"]], split=None)
    override = PairDataset([sets["a"], ManifestSource(str(sets["b"]), source="olat")], split=None)
    assert np.array_equal(relabelled.source_indices, override.source_indices)
    assert [r.source for r in relabelled.records] == [r.source for r in override.records]
    only_olat = PairDataset([sets["a"], sets["b_olat"]], split=None, sources="olat")
    assert len(only_olat) == 6 and set(only_olat.source_indices) == {1}
    assert len(PairDataset([sets["a"], sets["b_olat"]], split=None, sources=[0])) == 12
    with pytest.raises(ValueError, match="no items"):
        SourceMixSampler(PairDataset(sets["a"], split=None), p=0.5, seed=0)


def test_import_manifests_stays_free_of_torch():
    code = "import sys, manifests; sys.exit(1 if 'torch' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
