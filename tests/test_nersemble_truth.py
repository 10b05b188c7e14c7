"""truth.py's map scores see the whole face the relighting score renders (issue 20, dark20)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from nersemble_scan.truth import map_errors, outer_specular_errors
from renderers.synth_scan import synth_head


def test_outer_specular_error_sees_the_lobe_missing_outside_the_release_skin_mask():
    """A release whose k_s is exact inside its skin mask and a quarter of the truth outside it (seed 1's head at 192
    px: 0.24 of the truth on the forehead, temples and sides, where the relit face region looks): the inner score
    reads 0 and cannot tell; the outer one reads 0.75 off and a ratio of 0.25, and 0 for an exact map."""
    truth = synth_head(0, 64)
    truth = replace(truth, material=replace(truth.material, specular_f0=0.08))
    n = truth.skin_mask.shape[0]
    inner = np.zeros((n, n), bool)
    inner[n // 4 : 3 * n // 4, n // 4 : 3 * n // 4] = True
    face = truth.skin_mask > 0.5
    assert (face & inner).sum() > 100 and (face & ~inner).sum() > 100
    weak = np.where(inner[..., None], truth.specular_albedo, 0.25 * truth.specular_albedo).astype(np.float32)
    est = replace(truth, specular_albedo=weak, skin_mask=inner.astype(np.float32))
    assert map_errors(est, truth, face & inner)["specular_rel_err"] == 0.0  # what every k_s figure reported
    out = outer_specular_errors(est, truth, face & ~inner)
    assert abs(out["specular_rel_err_outer"] - 0.75) < 1e-4 and abs(out["specular_ratio_outer"] - 0.25) < 1e-4
    assert out["outer_texels"] == int((face & ~inner).sum())
    assert abs(outer_specular_errors(est, truth, face & ~inner, k_scale=4.0)["specular_rel_err_outer_scaled"]) < 1e-4
    exact = outer_specular_errors(replace(truth, skin_mask=inner.astype(np.float32)), truth, face & ~inner)
    assert exact["specular_rel_err_outer"] == 0.0 and exact["specular_ratio_outer"] == 1.0
    assert outer_specular_errors(est, truth, np.zeros((n, n), bool))["outer_texels"] == 0
