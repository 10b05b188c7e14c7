"""Multi-view texture fusion into UV space.

For every texel centre covered by the UV layout, its surface point and interpolated normal are found
(``raycast.rasterize_uv``); the point is projected into every camera and sampled (bilinear) when it is

- in front of the camera and inside the image,
- front-facing (cos of the angle between the normal and the direction to the camera > ``min_cos``),
- not occluded: the segment from the point (offset along its normal) to the camera centre hits nothing
  (Mitsuba ``ray_test`` against the mesh), so a camera behind the head contributes nothing to the face.

Weight of a sample: ``cos^angle_power`` × ``clip((d − margin) / ramp, 0, 1)`` (d = distance in pixels to the mesh's
silhouette edges in that view — the outer contour and inner occlusion contours, from a ray-cast depth map —,
margin = ``silhouette_margin_px``, ramp = ``silhouette_ramp_frac`` × image height) × ``floor + (1 - floor) · m``
(m = the view's validity/skin mask from the delighter, 1 when it gives none). Robust combination: the weighted
median of the samples' luminance; samples whose luminance differs from it by more than
``max(inlier_rel · median, inlier_abs)`` are dropped (a view that disagrees is suppressed) and the rest are averaged
with their weights. Texels without any inlier are filled from the nearest covered texel (seam/gutter dilation).
Coverage per texel = sum of the inlier weights (and the inlier view count).

Mixed pixels: a pixel the silhouette crosses holds the surface and whatever lies behind it (the backdrop, the
cheek behind the nose), and no weight makes it an observation of the surface — when every view of a texel sees it
near an edge, a weighted mean of such samples is still all mixture (under a low sun, up to 4x the albedo at the
jaw line). So samples closer than ``silhouette_margin_px`` (4 px) to an edge are dropped: the pixel centre nearest
the edge is up to 1 px from it and its footprint reaches it (d < 2), the bilinear footprint adds up to √2 px, and
half a pixel is left for calibration and geometry error. Texels seen only that close to an edge are not covered
(``coverage.png`` 0, filled by the dilation): at 192 px images that is ≈ 12 % of the texels the layout covers, at
2200 x 3208 / 2 0.2 %.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from hdri.sampling import bilinear
from hdri.sphere import luminance
from nersemble_scan.raycast import Raycaster, rasterize_uv
from renderers.camera import camera_centre

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FusionConfig:
    texture_size_px: int = 1024
    min_cos: float = 0.15
    angle_power: float = 2.0
    silhouette_ramp_frac: float = 0.02
    silhouette_margin_px: float = 4.0  # samples closer to a silhouette edge are mixed pixels: dropped
    mask_floor: float = 0.2
    inlier_rel: float = 0.12
    inlier_abs: float = 0.01
    normal_offset_m: float = 2e-4
    silhouette_max_height_px: int = 640  # silhouettes are ray cast at most this tall (then scaled)


@dataclass(frozen=True)
class View:
    """One camera's observation: ``image`` (H, W, 3) linear (raw or delighted), ``K`` for this image size,
    ``world_to_camera`` (4x4, OpenCV), optional ``mask`` (H, W) in [0, 1] (validity / skin, from the delighter)."""

    serial: str
    image: np.ndarray
    K: np.ndarray
    world_to_camera: np.ndarray
    mask: np.ndarray | None = None
    aux: np.ndarray | None = None  # (H, W) extra channel fused with the same weights (e.g. an image-space skin mask)


@dataclass(frozen=True)
class TexelSurface:
    """Texels covered by the UV layout: ``rows``/``cols`` (M,), ``points_m`` (M, 3), ``normals`` (M, 3) unit;
    ``size_px`` the texture side."""

    rows: np.ndarray
    cols: np.ndarray
    points_m: np.ndarray
    normals: np.ndarray
    size_px: int

    def to_image(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Scatter per-texel values (M, ...) into an (N, N, ...) image."""
        v = np.asarray(values)
        out = np.full((self.size_px, self.size_px) + v.shape[1:], fill, dtype=v.dtype)
        out[self.rows, self.cols] = v
        return out


def texel_surface(vertices_m: np.ndarray, faces: np.ndarray, uvs: np.ndarray, normals: np.ndarray,
                  size_px: int) -> TexelSurface:
    """Surface point and normal of every texel centre that a UV triangle covers."""
    face, bary = rasterize_uv(uvs, faces, size_px)
    rows, cols = np.nonzero(face >= 0)
    f = np.asarray(faces)[face[rows, cols]]
    b = bary[rows, cols]
    pts = np.einsum("mk,mkc->mc", b, np.asarray(vertices_m, np.float64)[f])
    nrm = np.einsum("mk,mkc->mc", b, np.asarray(normals, np.float64)[f])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return TexelSurface(rows, cols, pts, nrm, int(size_px))


@dataclass(frozen=True)
class ViewSamples:
    """Per-view samples of the texels: ``values`` (V, M, 3) float32, ``weights`` (V, M) float32 (0 = unusable),
    ``aux`` (V, M) float32 samples of the views' extra channel (NaN where a view has none)."""

    serials: tuple[str, ...]
    values: np.ndarray
    weights: np.ndarray
    aux: np.ndarray


def silhouette_distance_px(raycaster: Raycaster, K: np.ndarray, world_to_camera: np.ndarray, width: int, height: int,
                           max_height_px: int, depth_jump_m: float = 0.01) -> np.ndarray:
    """(H, W) float32: distance in pixels of this image from each covered pixel to the nearest silhouette edge (0
    outside): the outer contour and inner occlusion contours, where the ray-cast depth of neighbouring pixels jumps
    by more than ``depth_jump_m`` (e.g. the nose seen from the side)."""
    scale = min(1.0, max_height_px / height)
    w, h = max(1, int(round(width * scale))), max(1, int(round(height * scale)))
    k = np.diag([w / width, h / height, 1.0]) @ K
    depth = raycaster.depth(k, world_to_camera, w, h)
    cov = np.isfinite(depth)
    inside = cov & ~_far_side_of_jump(depth, depth_jump_m)
    dist = cv2.distanceTransform(np.pad(inside, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1] / scale
    if scale < 1.0:
        dist = cv2.resize(dist, (width, height), interpolation=cv2.INTER_LINEAR)
    return dist.astype(np.float32)


def _far_side_of_jump(depth: np.ndarray, jump_m: float) -> np.ndarray:
    """(H, W) bool: covered pixels whose depth exceeds a 4-neighbour's by more than ``jump_m`` (the occluded
    surface right behind an occluding contour, where misregistration bleeds the occluder's colour)."""
    pad = np.pad(depth, 1, constant_values=np.inf)
    nb = np.minimum.reduce([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth - nb > jump_m)


def _bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample (H, W[, C]) at continuous pixel coordinates (M, 2) (pixel centres at +0.5), edges clamped."""
    xy = np.asarray(xy, np.float64)
    return bilinear(image, xy[:, 0], xy[:, 1]).astype(np.float32)


def sample_views(surface: TexelSurface, views: list[View], raycaster: Raycaster, config: FusionConfig) -> ViewSamples:
    """Project every texel into every view: values and weights (see the module docstring)."""
    from tqdm import tqdm

    m = len(surface.rows)
    values = np.zeros((len(views), m, 3), np.float32)
    weights = np.zeros((len(views), m), np.float32)
    aux = np.full((len(views), m), np.nan, np.float32)
    for i, view in enumerate(tqdm(views, desc="project views", unit="view", leave=False, disable=len(views) < 4)):
        h, w = view.image.shape[:2]
        r, t = view.world_to_camera[:3, :3], view.world_to_camera[:3, 3]
        cam = surface.points_m @ r.T + t
        z = cam[:, 2]
        centre = camera_centre(view.world_to_camera)
        to_cam = centre - surface.points_m
        dist = np.linalg.norm(to_cam, axis=1)
        cos = np.sum(surface.normals * to_cam, axis=1) / np.maximum(dist, 1e-12)
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = (cam @ view.K.T)[:, :2] / z[:, None]
        ok = (z > 1e-6) & (cos > config.min_cos)
        ok &= (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
        idx = np.flatnonzero(ok)
        origins = surface.points_m[idx] + config.normal_offset_m * surface.normals[idx]
        blocked = raycaster.occluded(origins, np.broadcast_to(centre, origins.shape))
        idx = idx[~blocked]
        sil = silhouette_distance_px(raycaster, view.K, view.world_to_camera, w, h, config.silhouette_max_height_px)
        ramp = max(config.silhouette_ramp_frac * h, 1e-6)
        clear = _bilinear(sil, xy[idx]) - config.silhouette_margin_px
        wt = cos[idx] ** config.angle_power * np.clip(clear / ramp, 0.0, 1.0)
        if view.mask is not None:
            wt = wt * (config.mask_floor + (1.0 - config.mask_floor) * np.clip(_bilinear(view.mask, xy[idx]), 0, 1))
        values[i, idx] = _bilinear(view.image, xy[idx])
        weights[i, idx] = wt
        if view.aux is not None:
            aux[i, idx] = _bilinear(view.aux, xy[idx])
    return ViewSamples(tuple(v.serial for v in views), values, weights, aux)


def weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted median along axis 0 of (V, M) values with (V, M) non-negative weights; NaN where all weights are 0."""
    order = np.argsort(values, axis=0)
    v = np.take_along_axis(values, order, axis=0)
    w = np.take_along_axis(weights, order, axis=0)
    cw = np.cumsum(w, axis=0)
    total = cw[-1]
    k = np.argmax(cw >= 0.5 * total[None, :], axis=0)
    out = v[k, np.arange(values.shape[1])]
    return np.where(total > 0, out, np.nan)


@dataclass(frozen=True)
class FusionResult:
    """``texture`` (N, N, 3) float32 (dilated), ``weight_sum`` / ``inlier_views`` (N, N) float32 coverage,
    ``covered`` (N, N) bool (some inlier), ``geometry`` (N, N) bool (the UV layout covers the texel),
    ``inlier_weights`` (V, M) the weights actually used, ``aux`` (N, N) the fused extra channel (NaN where no view
    had one; not dilated), ``samples`` and ``surface`` for the light fit."""

    texture: np.ndarray
    weight_sum: np.ndarray
    inlier_views: np.ndarray
    covered: np.ndarray
    geometry: np.ndarray
    inlier_weights: np.ndarray
    aux: np.ndarray
    samples: ViewSamples
    surface: TexelSurface

    def views_used(self) -> list[str]:
        return [s for s, w in zip(self.samples.serials, self.inlier_weights.sum(axis=1), strict=True) if w > 0]


def dilate_fill(image: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill texels where ``known`` is False with the value of the nearest known texel (seam/gutter dilation)."""
    if known.all() or not known.any():
        return image
    _, (ri, ci) = distance_transform_edt(~known, return_indices=True)
    return image[ri, ci]


def combine(samples: ViewSamples, surface: TexelSurface, config: FusionConfig) -> FusionResult:
    """Robust per-texel combination of the view samples (module docstring) and dilation."""
    lum = luminance(samples.values)
    w = samples.weights.astype(np.float64)
    med = weighted_median(lum, w)
    tol = np.maximum(config.inlier_rel * np.abs(med), config.inlier_abs)
    inlier = (w > 0) & (np.abs(lum - med[None]) <= tol[None])
    wi = np.where(inlier, w, 0.0)
    wsum = wi.sum(axis=0)
    fused = np.einsum("vm,vmc->mc", wi, samples.values) / np.maximum(wsum, 1e-12)[:, None]
    covered_m = wsum > 0
    tex = surface.to_image(fused.astype(np.float32))
    covered = surface.to_image(covered_m, fill=False)
    geometry = surface.to_image(np.ones(len(surface.rows), bool), fill=False)
    tex = dilate_fill(tex, covered).astype(np.float32)
    has_aux = ~np.isnan(samples.aux)
    wa = np.where(has_aux, w, 0.0)
    aux = np.where(wa.sum(0) > 0, np.nansum(wa * np.nan_to_num(samples.aux), axis=0) / np.maximum(wa.sum(0), 1e-12),
                   np.nan)
    log.info("fusion: %d of %d layout texels covered (%.1f%%); %d views contribute", int(covered.sum()),
             int(geometry.sum()), 100.0 * covered.sum() / max(geometry.sum(), 1), int((wi.sum(1) > 0).sum()))
    return FusionResult(
        texture=tex,
        weight_sum=surface.to_image(wsum.astype(np.float32)),
        inlier_views=surface.to_image(inlier.sum(axis=0).astype(np.float32)),
        covered=covered,
        geometry=geometry,
        inlier_weights=wi.astype(np.float32),
        aux=surface.to_image(aux.astype(np.float32), fill=np.nan),
        samples=samples,
        surface=surface,
    )


def fuse(vertices_m: np.ndarray, faces: np.ndarray, uvs: np.ndarray, normals: np.ndarray, views: list[View],
         config: FusionConfig | None = None, raycaster: Raycaster | None = None) -> FusionResult:
    """Fuse the views into an N x N UV texture (N = ``config.texture_size_px``); mesh in the cameras' world frame."""
    cfg = config or FusionConfig()
    rc = raycaster or Raycaster(vertices_m, faces)
    surface = texel_surface(vertices_m, faces, uvs, normals, cfg.texture_size_px)
    return combine(sample_views(surface, views, rc, cfg), surface, cfg)
