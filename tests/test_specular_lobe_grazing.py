"""``specular.lobe_signal`` at grazing mirror views (review23a): float32 texels and cameras, n·ω_o 1e-2 … 1e-4, the
view the mirror image of a sky cell about the normal (the half vector on the normal: the lobe's peak)."""

from __future__ import annotations

import warnings

import numpy as np


def test_lobe_signal_at_grazing_mirror_views_is_the_renderers_lobe_in_float64():
    """Finite, no floating-point warning, and equal to Σ_j L_j · transfer_j · ``renderers.material.ggx_lobe`` with
    the half vector formed in float64 from the same (float32-rounded) geometry, to 1e-4: |ω_i + ω_o|² formed from a
    float32 ω_o cancels below its rounding at these views (the lobe was off by up to ~13x at n·ω_o = 1e-4)."""
    import trimesh

    from nersemble_scan.envfit import EnvFit, light_grid, transfer
    from nersemble_scan.raycast import Raycaster
    from nersemble_scan.specular import SpecularConfig, lobe_signal
    from renderers.material import ggx_lobe

    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    rc = Raycaster(np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64))
    h, rough, cfg = 32, 0.30, SpecularConfig()
    dirs, omega = light_grid(h)
    rng = np.random.default_rng(0)
    sky = rng.uniform(0.2, 1.5, (len(dirs), 3))
    efit = EnvFit(light=sky.reshape(h, 2 * h, 3).astype(np.float32), albedo=np.zeros((1, 3)),
                  irradiance=np.zeros((1, 3)), data_rel=0.0, light_rel=0.0, iterations=1, prior="test",
                  sun_direction=None, sun_rgb=None)
    for co in (1e-2, 1e-3, 1e-4):
        for _ in range(6):
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            d = dirs[np.argmin(np.abs(dirs @ n - co))]  # the cell nearest n·ω = co; the view: its mirror about n
            cam = 0.1 * n + 0.5 * (2.0 * (n @ d) * n - d)
            p32, n32, c32 = (x.astype(np.float32)[None] for x in (0.1 * n, n, cam))
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                sig = lobe_signal(rc, p32, n32, c32, efit, np.eye(3), h, (rough,), cfg)[0, 0, 0]
            p, nn, c = (x[0].astype(np.float64) for x in (p32, n32, c32))
            w = (c - p) / np.linalg.norm(c - p)
            hv = dirs + w
            cos_h = np.minimum(hv @ nn / np.linalg.norm(hv, axis=1), 1.0)
            t = transfer(rc, p[None], nn[None], dirs, omega, cfg.normal_offset_m)[0].astype(np.float64)
            want = (t * np.where(t > 0, ggx_lobe(dirs @ nn, nn @ w, cos_h, rough), 0.0)) @ sky
            assert np.all(np.isfinite(sig)) and np.all(want > 0)
            np.testing.assert_allclose(sig, want, rtol=1e-4, err_msg=f"n.wo {float(nn @ w):.2e}")
