"""The specular stage's light refinement sees the whole covered head, not only the landmark skin mask (dark20)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from test_nersemble_specular import _shaded_sphere


def test_refinement_spread_over_the_covered_head_lifts_the_k_s_outside_the_skin_mask():
    """Seed 1's dark head at 192 px: refined on the landmark skin mask's texels alone, the light's lower sky came out
    x1.75 and the k_s on the forehead, temples and sides (outside the mask, inside the relit face) 0.24 of the truth
    (0.67 with the true light; relit studio from below 22.97 dB). The same on the shaded-side sphere: the sunlit side
    is the skin mask, the shaded side the rest, and the given sky is too bright where only the shaded side reflects.
    Spread over the covered texels (the default) the refinement takes it out and the shaded side's k_s rises; spread
    over the skin alone (before) it stays the given sky's."""
    from nersemble_scan.specular import SpecularConfig, fit_specular

    k_true = 0.06
    c = _shaded_sphere(k_true, 0.005)
    shade = c["shade"]
    out = {}
    for region in ("covered", "skin"):
        cfg = replace(
            SpecularConfig(),
            refine_texels=len(c["pts"]) // 20,
            roughness_grid=(0.3, 0.35, 0.4),
            refine_spread_region=region,
        )
        fit = fit_specular(
            c["rc"],
            c["pts"],
            c["nrm"],
            c["cams"],
            c["values"],
            np.ones(c["values"].shape[:2]),
            c["given"],
            np.eye(3),
            c["h"],
            ~shade,
            c["rows"],
            c["cols"],
            c["size"],
            cfg,
        )
        out[region] = float(np.median(fit.k_s[shade]) / k_true)
    print(f"shaded side's k_s / truth: {out}")
    assert out["covered"] > out["skin"] + 0.08
    assert abs(out["covered"] - 1.0) < abs(out["skin"] - 1.0)
