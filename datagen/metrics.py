"""The paper's albedo evaluation metric: 6-parameter colour fit inside the skin mask, then PSNR / SSIM / LPIPS.

Delighting recovers albedo only up to a per-channel scale (and a small offset), so before comparing, the
prediction P is mapped to the ground truth G by an affine per-channel fit inside the mask M:

    (a_c, b_c) = argmin  sum_{p in M} (a_c P_c(p) + b_c - G_c(p))^2      c in {R, G, B}  (6 parameters)

Then, on the fitted prediction (clipped to [0, 1] by default):
- PSNR inside the mask: MSE averaged over the masked pixels and the three channels, PSNR = 10 log10(1 / MSE)
  (data range 1; +inf when MSE == 0).
- SSIM inside the mask: ``skimage.metrics.structural_similarity(G', P', data_range=1, channel_axis=-1,
  full=True)`` gives the SSIM map (default 7x7 uniform window); it is averaged over the masked pixels and the
  channels.  G' and P' are G and the fitted P with the pixels *outside* the mask set to 0, so nothing
  outside the mask can change any value.
- LPIPS (AlexNet) on G' and P', only when the ``lpips`` package and its backbone weights are present locally
  (nothing is downloaded); otherwise the value is omitted and ``lpips_note`` says why.

Images are (H, W, 3) float in [0, 1] (whatever space the caller compares in; the paper compares the sRGB
PNGs of its layout), masks (H, W): a pixel is inside when mask > 0.5.
"""

from __future__ import annotations

import importlib.util
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MIN_MASK_PIXELS = 16


@dataclass(frozen=True)
class ColorFit:
    """Per-channel affine fit: fitted = scale * pred + bias. Arrays of shape (3,)."""

    scale: np.ndarray
    bias: np.ndarray

    def apply(self, image: np.ndarray) -> np.ndarray:
        return np.asarray(image, np.float64) * self.scale + self.bias


@dataclass(frozen=True)
class EvalResult:
    """Metric values for one image. ``lpips`` is None when unavailable (see ``lpips_note``)."""

    psnr_db: float
    ssim: float
    lpips: float | None
    mask_pixels: int
    fit: ColorFit
    lpips_note: str = ""

    def to_json(self) -> dict:
        d = {
            "psnr_db": None if math.isinf(self.psnr_db) else float(self.psnr_db),
            "psnr_is_inf": bool(math.isinf(self.psnr_db)),
            "ssim": float(self.ssim),
            "mask_pixels": int(self.mask_pixels),
            "fit_scale": [float(v) for v in self.fit.scale],
            "fit_bias": [float(v) for v in self.fit.bias],
        }
        if self.lpips is not None:
            d["lpips"] = float(self.lpips)
        else:
            d["lpips_note"] = self.lpips_note
        return d


def _check(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.asarray(pred, np.float64)
    g = np.asarray(gt, np.float64)
    m = np.asarray(mask)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"prediction must be (H, W, 3), got {p.shape}")
    if g.shape != p.shape:
        raise ValueError(f"ground truth shape {g.shape} differs from prediction {p.shape}")
    if m.ndim == 3 and m.shape[2] == 1:
        m = m[..., 0]
    if m.shape != p.shape[:2]:
        raise ValueError(f"mask must be (H, W) = {p.shape[:2]}, got {m.shape}")
    inside = m.astype(np.float64) > 0.5
    n = int(inside.sum())
    if n < MIN_MASK_PIXELS:
        raise ValueError(f"mask has {n} pixels inside; need at least {MIN_MASK_PIXELS}")
    if not (np.all(np.isfinite(p[inside])) and np.all(np.isfinite(g[inside]))):
        raise ValueError("prediction or ground truth has NaN/inf inside the mask")
    return p, g, inside


def fit_color(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> ColorFit:
    """Least-squares per-channel scale and bias (6 parameters) mapping ``pred`` to ``gt`` inside ``mask``.

    A constant prediction channel (zero variance) gets scale 0 and bias = mean of gt (the best constant).
    """
    p, g, inside = _check(pred, gt, mask)
    scale = np.zeros(3)
    bias = np.zeros(3)
    for c in range(3):
        x = p[..., c][inside]
        y = g[..., c][inside]
        xm, ym = x.mean(), y.mean()
        var = np.mean((x - xm) ** 2)
        if var <= 1e-20:
            scale[c], bias[c] = 0.0, ym
        else:
            scale[c] = np.mean((x - xm) * (y - ym)) / var
            bias[c] = ym - scale[c] * xm
    return ColorFit(scale, bias)


def masked_psnr(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, data_range: float = 1.0) -> float:
    """PSNR (dB) over the masked pixels and all channels; +inf for identical values."""
    p, g, inside = _check(pred, gt, mask)
    mse = float(np.mean((p[inside] - g[inside]) ** 2))
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(data_range**2 / mse)


def masked_ssim(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """SSIM map (skimage, data_range=1, 7x7 window) averaged inside the mask; outside pixels zeroed first."""
    from skimage.metrics import structural_similarity

    p, g, inside = _check(pred, gt, mask)
    pz = np.where(inside[..., None], p, 0.0)
    gz = np.where(inside[..., None], g, 0.0)
    _, smap = structural_similarity(gz, pz, data_range=1.0, channel_axis=-1, full=True)
    return float(smap[inside].mean())


def lpips_status() -> tuple[bool, str]:
    """Whether LPIPS can run offline: the ``lpips`` package plus torchvision's AlexNet weights in the torch cache."""
    if importlib.util.find_spec("lpips") is None:
        return False, "LPIPS omitted: the 'lpips' package is not installed (pip install lpips; weights must be local)"
    if importlib.util.find_spec("torchvision") is None:
        return False, "LPIPS omitted: torchvision (needed by lpips) is not installed"
    try:
        import torch

        hub = Path(torch.hub.get_dir()) / "checkpoints"
    except Exception as exc:  # pragma: no cover - torch always importable here
        return False, f"LPIPS omitted: torch hub dir unavailable ({exc})"
    if not any(hub.glob("alexnet-*.pth")):
        return False, f"LPIPS omitted: AlexNet backbone weights not found in {hub} (nothing is downloaded)"
    return True, ""


_LPIPS_MODEL = None


def masked_lpips(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """LPIPS (AlexNet) between gt and pred with outside-mask pixels zeroed. Raises if unavailable."""
    ok, why = lpips_status()
    if not ok:
        raise RuntimeError(why)
    global _LPIPS_MODEL
    import lpips  # type: ignore[import-not-found]
    import torch

    p, g, inside = _check(pred, gt, mask)
    if _LPIPS_MODEL is None:
        _LPIPS_MODEL = lpips.LPIPS(net="alex", verbose=False).eval()

    def to_t(a: np.ndarray) -> torch.Tensor:
        a = np.where(inside[..., None], a, 0.0)
        return torch.from_numpy((a * 2.0 - 1.0).transpose(2, 0, 1)[None].astype(np.float32))

    with torch.no_grad():
        return float(_LPIPS_MODEL(to_t(g), to_t(p)).item())


def evaluate(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, *, clip: bool = True,
             with_lpips: bool = True) -> EvalResult:
    """The full metric for one image: fit the 6 parameters in the mask, then PSNR, SSIM, LPIPS (if local)."""
    fit = fit_color(pred, gt, mask)
    p, g, inside = _check(pred, gt, mask)
    fitted = fit.apply(p)
    if clip:
        fitted = np.clip(fitted, 0.0, 1.0)
    psnr = masked_psnr(fitted, g, inside)
    ssim = masked_ssim(fitted, g, inside)
    lp, note = None, ""
    if with_lpips:
        ok, note = lpips_status()
        if ok:
            lp = masked_lpips(fitted, g, inside)
        else:
            log.info("%s", note)
    else:
        note = "LPIPS not requested"
    return EvalResult(psnr, ssim, lp, int(inside.sum()), fit, note)


def summarize(results: list[EvalResult]) -> dict:
    """Means over images (PSNR mean over finite values; count of infinite ones reported)."""
    if not results:
        raise ValueError("no results to summarize")
    finite = [r.psnr_db for r in results if not math.isinf(r.psnr_db)]
    out = {
        "images": len(results),
        "psnr_db_mean": float(np.mean(finite)) if finite else None,
        "psnr_inf_count": len(results) - len(finite),
        "ssim_mean": float(np.mean([r.ssim for r in results])),
    }
    lp = [r.lpips for r in results if r.lpips is not None]
    if lp:
        out["lpips_mean"] = float(np.mean(lp))
    else:
        out["lpips_note"] = results[0].lpips_note
    return out
