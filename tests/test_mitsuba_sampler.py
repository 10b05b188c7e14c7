"""Mitsuba renders exactly the samples per pixel asked for (issue 21: ``ldsampler`` took 4 for a request of 1).

- the sampler of a loaded sensor (``renderers.mitsuba_backend.sensor_dict``) keeps the requested count, and still
  does after ``mi.render`` with that spp (which resets the sampler's count);
- physics: a 1-spp render has the pixel variance of one sample, 4x that of a 4-sample render with the independent
  sampler (whose variance scales exactly as 1/N; the stratified samplers do better than 1/N, so they would not
  give a clean 4).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datagen.consistency import uv_sphere_scan
from hdri.library import builtin_hdri_dir, load_map
from renderers import mitsuba_backend as mb
from renderers.camera import intrinsics, look_at
from renderers.scene import CameraSpec, EnvironmentSpec, RenderSpec, Scene

pytestmark = pytest.mark.mitsuba

SPPS = [1, 2, 3, 4, 8, 9, 16, 32, 64]
SIZE_PX = 24


def tiny_camera() -> CameraSpec:
    return CameraSpec(SIZE_PX, SIZE_PX, intrinsics(SIZE_PX, SIZE_PX, 40.0), look_at((0, 0, 0.5), (0, 0, 0)))


@pytest.mark.parametrize("spp", SPPS)
def test_loaded_sampler_keeps_the_requested_count(spp):
    pytest.importorskip("mitsuba")
    from renderers.mitsuba_variant import mitsuba

    mi = mitsuba()
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 2},
            "emitter": {"type": "constant"},
            "sensor": mb.sensor_dict(tiny_camera(), spp),
        }
    )
    assert scene.sensors()[0].sampler().sample_count() == spp
    mi.render(scene, seed=0, spp=spp)
    assert mb.rendered_spp(scene, spp) == spp


def test_a_render_that_rounds_the_count_is_refused():
    pytest.importorskip("mitsuba")
    from renderers.mitsuba_variant import mitsuba

    mi = mitsuba()
    sensor = mb.sensor_dict(tiny_camera(), 4)
    sensor["sampler"] = {"type": "ldsampler", "sample_count": 1}  # Mitsuba rounds it up to 4
    scene = mi.load_dict({"type": "scene", "sensor": sensor})
    with pytest.raises(RuntimeError, match="rendered 4 samples per pixel for a requested 1"):
        mb.rendered_spp(scene, 1)


def test_one_spp_has_the_variance_of_one_sample(monkeypatch):
    pytest.importorskip("mitsuba")
    path = builtin_hdri_dir() / "studio.exr"
    env = load_map(path)
    scan = uv_sphere_scan(radius_m=0.1)  # fills the view: every pixel sees the sphere

    def variance(spp: int) -> float:
        """Per-pixel variance of a render at ``spp``, from the difference of two seeds."""
        a, b = (
            mb.render_beauty(
                Scene(
                    scan=Path("."),
                    camera=tiny_camera(),
                    environment=EnvironmentSpec(path, np.eye(3), 1.0),
                    render=RenderSpec(spp=spp, seed=seed, max_bounces=1),
                ),
                scan,
                env,
            )
            for seed in (2, 3)
        )
        return float(np.mean((a.astype(np.float64) - b) ** 2) / 2.0)

    one = variance(1)
    monkeypatch.setattr(mb, "sampler_dict", lambda n: {"type": "independent", "sample_count": int(n)})
    four = variance(4)
    # Measured 3.8-4.2 over three seed pairs (these: 4.0); a 1-spp render of 4 stratified samples (before
    # issue 21) gave 0.32.
    assert 3.2 < one / four < 5.0


def test_threaded_probes_leave_the_log_level_as_it_was():
    """``kept_sample_count`` on many threads at once (cache misses): each silences Mitsuba's log while it probes, and
    the process's level ends where it began (overlapping save / restore left it at Error)."""
    pytest.importorskip("mitsuba")
    import concurrent.futures

    from renderers.mitsuba_variant import mitsuba

    mi = mitsuba()
    before = mi.log_level()
    assert before != mi.LogLevel.Error  # else the test could not tell
    for _ in range(10):
        mb.kept_sample_count.cache_clear()
        with concurrent.futures.ThreadPoolExecutor(8) as pool:
            counts = list(pool.map(lambda n: mb.kept_sample_count("multijitter", n, mi.variant()), range(1, 100)))
        assert mi.log_level() == before
    assert all(c >= n for n, c in zip(range(1, 100), counts, strict=True))  # rounded up, never down


def test_both_renders_check_the_rendered_count(monkeypatch):
    """``render_beauty`` and ``render_first_hit`` each read their sensor's count back (``rendered_spp``) for the spp
    they asked for: removing either check fails here."""
    pytest.importorskip("mitsuba")
    from renderers.passes import aux_spp

    checked: list[int] = []
    real = mb.rendered_spp

    def spy(loaded_scene, requested: int) -> int:
        checked.append(int(requested))
        return real(loaded_scene, requested)

    monkeypatch.setattr(mb, "rendered_spp", spy)
    path = builtin_hdri_dir() / "studio.exr"
    render = RenderSpec(spp=2, seed=0, max_bounces=1)
    scene = Scene(scan=Path("."), camera=tiny_camera(), environment=EnvironmentSpec(path, np.eye(3), 1.0),
                  render=render)  # fmt: skip
    scan = uv_sphere_scan(radius_m=0.1)
    mb.render_beauty(scene, scan, load_map(path))
    assert checked == [2]
    mb.render_first_hit(scene, scan, None)
    assert checked == [2, aux_spp(render)]


def test_bench_denoise_sweeps_mitsuba_at_every_stratified_count_of_the_blender_sweep():
    """bench/bench_denoise.py's default Mitsuba sweep holds every count of its Blender sweep that a stratified
    Mitsuba sampler keeps (read back from the loaded sampler), so both backends' crossings are bracketed at the same
    counts (issue 21 leftover: 8, Cycles' 512² crossing, kept by ``multijitter``, was missing), and only such counts
    (an ``independent`` count would be noisier than the stratified one below it and garble the sweep)."""
    import importlib.util

    pytest.importorskip("mitsuba")
    spec = importlib.util.spec_from_file_location(
        "bench_denoise", Path(__file__).parents[1] / "bench" / "bench_denoise.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    sweep = bench.DEFAULT_SWEEP
    stratified = {n for n in sweep["blender"] if mb.sampler_dict(n)["type"] != "independent"}
    assert stratified <= set(sweep["mitsuba"]), sorted(stratified - set(sweep["mitsuba"]))
    assert all(mb.sampler_dict(n)["type"] != "independent" for n in sweep["mitsuba"])
    assert sweep["mitsuba"] == sorted(set(sweep["mitsuba"]))
