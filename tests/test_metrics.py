"""The evaluation metric: 6-parameter fit, masked PSNR/SSIM, LPIPS availability."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datagen import metrics


def _rng(*k: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([1234, *k]))


def _smooth_image(rng: np.random.Generator, h: int = 64, w: int = 64) -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    img = gaussian_filter(rng.random((h, w, 3)), sigma=(2, 2, 0))
    img = (img - img.min()) / (img.max() - img.min())
    return 0.1 + 0.8 * img


def _disk_mask(h: int = 64, w: int = 64, r: float = 24) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    return ((xx - w / 2) ** 2 + (yy - h / 2) ** 2 < r**2).astype(np.float32)


def test_fit_recovers_known_scale_and_bias():
    rng = _rng(0)
    gt = _smooth_image(rng)
    scale = np.array([1.7, 0.6, 2.3])
    bias = np.array([-0.05, 0.1, 0.02])
    # Prediction = inverse map of gt, so the ideal fit is exactly (1/scale, -bias/scale).
    pred = (gt - bias) / scale
    mask = _disk_mask()
    fit = metrics.fit_color(pred, gt, mask)
    np.testing.assert_allclose(fit.scale, scale, rtol=1e-10)
    np.testing.assert_allclose(fit.bias, bias, atol=1e-10)
    res = metrics.evaluate(pred, gt, mask, with_lpips=False)
    assert res.psnr_db > 150 or math.isinf(res.psnr_db)
    assert res.ssim == pytest.approx(1.0, abs=1e-9)


def test_fit_matches_numpy_lstsq_with_noise():
    rng = _rng(1)
    gt = _smooth_image(rng)
    pred = 0.5 * gt + 0.2 + 0.05 * rng.standard_normal(gt.shape)
    mask = _disk_mask()
    fit = metrics.fit_color(pred, gt, mask)
    inside = mask > 0.5
    for c in range(3):
        a = np.c_[pred[..., c][inside], np.ones(inside.sum())]
        (s, b), *_ = np.linalg.lstsq(a, gt[..., c][inside], rcond=None)
        assert fit.scale[c] == pytest.approx(s, rel=1e-9)
        assert fit.bias[c] == pytest.approx(b, abs=1e-9)


def test_psnr_only_inside_mask():
    rng = _rng(2)
    gt = _smooth_image(rng)
    pred = np.clip(gt + 0.03 * rng.standard_normal(gt.shape), 0, 1)
    mask = _disk_mask()
    base = metrics.evaluate(pred, gt, mask, with_lpips=False)
    outside = mask < 0.5
    pred2 = pred.copy()
    gt2 = gt.copy()
    pred2[outside] = rng.random((outside.sum(), 3))
    gt2[outside] = 0.0
    other = metrics.evaluate(pred2, gt2, mask, with_lpips=False)
    assert other.psnr_db == pytest.approx(base.psnr_db, abs=1e-9)
    assert other.ssim == pytest.approx(base.ssim, abs=1e-12)
    np.testing.assert_allclose(other.fit.scale, base.fit.scale)
    # ...while a change inside the mask does change the value.
    pred3 = pred.copy()
    pred3[~outside] = np.clip(pred3[~outside] + 0.05 * rng.standard_normal(((~outside).sum(), 3)), 0, 1)
    assert metrics.evaluate(pred3, gt, mask, with_lpips=False).psnr_db < base.psnr_db - 1.0


def test_psnr_closed_form_and_ssim_identity():
    gt = np.full((32, 32, 3), 0.5)
    pred = gt + 0.01  # constant offset
    mask = np.ones((32, 32))
    assert metrics.masked_psnr(pred, gt, mask) == pytest.approx(40.0, abs=1e-9)  # 10 log10(1 / 1e-4)
    img = _smooth_image(_rng(3))
    assert metrics.masked_ssim(img, img, _disk_mask()) == pytest.approx(1.0, abs=1e-12)
    assert metrics.masked_ssim(img[::-1], img, _disk_mask()) < 0.9


def test_lpips_omitted_with_clear_message_or_computed():
    img = _smooth_image(_rng(4))
    res = metrics.evaluate(img, img, _disk_mask())
    ok, why = metrics.lpips_status()
    if ok:
        assert res.lpips == pytest.approx(0.0, abs=1e-4)
    else:
        assert res.lpips is None
        assert "LPIPS omitted" in res.lpips_note
        assert "lpips" not in res.to_json() and "lpips_note" in res.to_json()


def test_bad_inputs_rejected():
    img = np.zeros((8, 8, 3))
    with pytest.raises(ValueError, match="mask"):
        metrics.fit_color(img, img, np.zeros((8, 8)))
    with pytest.raises(ValueError, match="shape"):
        metrics.fit_color(img, np.zeros((8, 9, 3)), np.ones((8, 8)))
