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
2200 x 3208 / 2 0.2 %. The margin is in the pixels of the views given (the ramp, a fraction of their height, is not): a view box-downsampled by
``f`` (the release's analysis prefilter, ``release.analysis_view_factor``) drops samples within ``f`` x 4 pixels of
the image it came from — a stated choice, docs/nersemble_scan.md "The analysis views prefiltered".

Clipped samples: a view may carry ``clipped`` (H, W) bool, the pixels the camera cut at its 8-bit top before the
colour calibration (``reader.read_frame_clipped``). A sample is flagged (``ViewSamples.clipped``) when any of its
bilinear taps with a non-zero weight falls on such a pixel; the flag does not change the fusion's weights (the
luminance inliers already drop a view that sees a highlight), it is read by ``envfit.unsaturated_weights`` for the
specular fits.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from hdri.sampling import apply_taps, bilinear, bilinear_taps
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
    # samples closer to a silhouette edge are mixed pixels: dropped. In the pixels of the views fused: the release's
    # prefiltered analysis views (box-downsampled f x) drop f x 4 px of the views as captured (module docstring)
    silhouette_margin_px: float = 4.0
    mask_floor: float = 0.2
    inlier_rel: float = 0.12
    inlier_abs: float = 0.01
    normal_offset_m: float = 2e-4
    silhouette_max_height_px: int = 640  # silhouettes are ray cast at most this tall (distances in image pixels)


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
    clipped: np.ndarray | None = None  # (H, W) bool: clipped in the encoded values (module docstring); None: none known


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
    tri = face[rows, cols]
    del face
    vertices, vnormals, faces = (np.asarray(vertices_m, np.float64), np.asarray(normals, np.float64),
                                 np.asarray(faces))  # fmt: skip
    pts, nrm = np.empty((len(rows), 3)), np.empty((len(rows), 3))
    block = 1 << 20  # texels per block: the (block, 3, 3) corner gathers stay small at 4096² and up
    for start in range(0, len(rows), block):
        sl = slice(start, start + block)
        f = faces[tri[sl]]
        b = bary[rows[sl], cols[sl]]
        pts[sl] = np.einsum("mk,mkc->mc", b, vertices[f])
        nrm[sl] = np.einsum("mk,mkc->mc", b, vnormals[f])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return TexelSurface(rows, cols, pts, nrm, int(size_px))


@dataclass(frozen=True, eq=False)  # array fields: compared by identity
class SilhouetteMap:
    """One view's :func:`silhouette_distance_px` map ``distance_px`` (h, w) float32 at the ray-cast size, with what
    it was cast for: the view's ``serial``, ``K`` (3, 3) and ``world_to_camera`` (4, 4) and its image size
    ``image_wh_px`` (width, height). A fusion given the map checks them against its view (another view, pose or
    image scale, e.g. a box-downsampled copy, is refused); the mesh is not recorded (the caller's raycaster)."""

    serial: str
    K: np.ndarray
    world_to_camera: np.ndarray
    image_wh_px: tuple[int, int]
    distance_px: np.ndarray


@dataclass(frozen=True)
class ViewSamples:
    """Per-view samples of the texels: ``values`` (V, M, 3) float32, ``weights`` (V, M) float32 (0 = unusable),
    ``aux`` (V, M) float32 samples of the views' extra channel (NaN where a view has none); ``silhouettes`` the
    views' :func:`view_silhouettes` maps the weights came from (pass them on to fuse the same views again);
    ``clipped`` (V, M) bool: a tap of the sample is on a pixel clipped in the encoded values (module docstring; False
    where a view carries no mask)."""

    serials: tuple[str, ...]
    values: np.ndarray
    weights: np.ndarray
    aux: np.ndarray
    silhouettes: tuple[SilhouetteMap, ...]
    clipped: np.ndarray


def silhouette_distance_px(raycaster: Raycaster, K: np.ndarray, world_to_camera: np.ndarray, width: int, height: int,
                           max_height_px: int, depth_jump_m: float = 0.01) -> np.ndarray:
    """(h, w) float32 at the ray-cast size (:func:`silhouette_size_px`): distance in pixels of this ``width`` x
    ``height`` image from each covered pixel to the nearest silhouette edge (0 outside): the outer contour and inner
    occlusion contours, where the ray-cast depth of neighbouring pixels jumps by more than ``depth_jump_m`` (e.g. the
    nose seen from the side). Sample it at the image's pixel coordinates with :func:`sample_scaled`."""
    w, h = silhouette_size_px(width, height, max_height_px)
    scale = min(1.0, max_height_px / height)
    k = np.diag([w / width, h / height, 1.0]) @ K
    depth = raycaster.depth(k, world_to_camera, w, h)
    cov = np.isfinite(depth)
    inside = cov & ~_far_side_of_jump(depth, depth_jump_m)
    dist = cv2.distanceTransform(np.pad(inside, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1] / scale
    return dist.astype(np.float32)


def silhouette_size_px(width: int, height: int, max_height_px: int) -> tuple[int, int]:
    """(w, h): the size a ``width`` x ``height`` image's silhouette map is ray cast at (at most ``max_height_px``
    tall, the aspect kept)."""
    scale = min(1.0, max_height_px / height)
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


def view_silhouettes(views: list[View], raycaster: Raycaster, config: FusionConfig) -> tuple[SilhouetteMap, ...]:
    """Every view's :func:`silhouette_distance_px` map (one ray cast per view) with the camera it was cast for: cast
    once, shared by every fusion of these views with this ``config.silhouette_max_height_px`` (:func:`fuse`,
    :func:`fuse_texture`)."""
    return tuple(SilhouetteMap(v.serial, v.K, v.world_to_camera, (v.image.shape[1], v.image.shape[0]),
                               silhouette_distance_px(raycaster, v.K, v.world_to_camera, v.image.shape[1],
                                                      v.image.shape[0], config.silhouette_max_height_px))
                 for v in views)  # fmt: skip


def _checked_silhouettes(views: list[View], silhouettes: tuple[SilhouetteMap, ...], config: FusionConfig) -> None:
    """Raise unless ``silhouettes`` are one map per view, cast for that view (serial, K, pose, image size) at the
    size :func:`view_silhouettes` casts them for ``config``."""
    if len(silhouettes) != len(views):
        raise ValueError(f"{len(silhouettes)} silhouette maps for {len(views)} views")
    for v, sil in zip(views, silhouettes, strict=True):
        wh = (v.image.shape[1], v.image.shape[0])
        same_camera = np.array_equal(sil.K, v.K) and np.array_equal(sil.world_to_camera, v.world_to_camera)
        if sil.serial != v.serial or sil.image_wh_px != wh or not same_camera:
            raise ValueError(f"view {v.serial} ({wh[0]} x {wh[1]}): silhouette map cast for view {sil.serial} "
                             f"({sil.image_wh_px[0]} x {sil.image_wh_px[1]}) or another K / pose")  # fmt: skip
        w, h = silhouette_size_px(wh[0], wh[1], config.silhouette_max_height_px)
        if sil.distance_px.shape != (h, w):
            raise ValueError(f"view {v.serial}: silhouette map {sil.distance_px.shape}, expected {(h, w)} (another "
                             "silhouette_max_height_px or other views?)")  # fmt: skip


def sample_scaled(image: np.ndarray, xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear samples of a map covering a ``width`` x ``height`` image at a smaller size, at continuous pixel
    coordinates (M, 2) of the full image (continuous coordinates scale exactly)."""
    h, w = image.shape[:2]
    return _bilinear(image, np.asarray(xy, np.float64) * np.array([w / width, h / height]))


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


def _sample_view(points_m: np.ndarray, normals: np.ndarray, view: View, sil: np.ndarray, raycaster: Raycaster,
                 config: FusionConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """One view's samples of the texels given (points/normals (M, 3)): (indices of the texels it sees, values
    (k, 3) float32, weights (k,), aux (k,) or None, clipped (k,) bool or None); ``sil`` the view's
    :func:`silhouette_distance_px` map. Texels facing away are dropped before anything else is computed for them."""
    h, w = view.image.shape[:2]
    r, t = view.world_to_camera[:3, :3], view.world_to_camera[:3, 3]
    centre = camera_centre(view.world_to_camera)
    to_cam = centre - points_m
    dist = np.linalg.norm(to_cam, axis=1)
    cos = np.sum(normals * to_cam, axis=1) / np.maximum(dist, 1e-12)
    idx = np.flatnonzero(cos > config.min_cos)
    cam = points_m[idx] @ r.T + t
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = (cam @ view.K.T)[:, :2] / z[:, None]
    ok = (z > 1e-6) & (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    idx, xy = idx[ok], xy[ok]
    origins = points_m[idx] + config.normal_offset_m * normals[idx]
    seen = ~raycaster.occluded(origins, np.broadcast_to(centre, origins.shape))
    idx, xy = idx[seen], xy[seen]
    taps = bilinear_taps(h, w, xy[:, 0], xy[:, 1])  # one set of taps for every map of this view
    ramp = max(config.silhouette_ramp_frac * h, 1e-6)
    clear = sample_scaled(sil, xy, w, h) - config.silhouette_margin_px
    wt = cos[idx] ** config.angle_power * np.clip(clear / ramp, 0.0, 1.0)
    if view.mask is not None:
        wt = wt * (config.mask_floor + (1.0 - config.mask_floor) * np.clip(apply_taps(view.mask, taps), 0, 1))
    aux = None if view.aux is None else apply_taps(view.aux, taps).astype(np.float32)
    return idx, apply_taps(view.image, taps).astype(np.float32), wt, aux, _clipped_taps(view.clipped, taps)


def _clipped_taps(clipped: np.ndarray | None, taps: tuple[np.ndarray, ...]) -> np.ndarray | None:
    """(k,) bool: some tap of non-zero weight is on a clipped pixel of the (H, W) mask (None: no mask)."""
    if clipped is None:
        return None
    xa, xb, fx, ya, yb, fy = taps
    c = np.asarray(clipped, bool)
    return (((c[ya, xa] & (fx < 1) | c[ya, xb] & (fx > 0)) & (fy < 1))
            | ((c[yb, xa] & (fx < 1) | c[yb, xb] & (fx > 0)) & (fy > 0)))


def sample_views(surface: TexelSurface, views: list[View], raycaster: Raycaster, config: FusionConfig,
                 silhouettes: tuple[SilhouetteMap, ...] | None = None) -> ViewSamples:
    """Project every texel into every view: values and weights (see the module docstring); ``silhouettes`` from
    :func:`view_silhouettes` (cast here when not given)."""
    sils = view_silhouettes(views, raycaster, config) if silhouettes is None else silhouettes
    _checked_silhouettes(views, sils, config)
    return _project(surface.points_m, surface.normals, views, sils, raycaster, config, progress=len(views) >= 4)


def _project(points_m: np.ndarray, normals: np.ndarray, views: list[View], silhouettes: tuple[SilhouetteMap, ...],
             raycaster: Raycaster, config: FusionConfig, progress: bool = False) -> ViewSamples:
    """Every view's samples of the texels given (points/normals (M, 3)), scattered into (V, M) arrays."""
    from manifests.progress import tqdm

    m = len(points_m)
    values = np.zeros((len(views), m, 3), np.float32)
    weights = np.zeros((len(views), m), np.float32)
    aux = np.full((len(views), m), np.nan, np.float32)
    clipped = np.zeros((len(views), m), bool)
    for i, view in enumerate(tqdm(views, desc="project views", unit="view", leave=False, disable=not progress)):
        idx, vals, wts, a, c = _sample_view(points_m, normals, view, silhouettes[i].distance_px, raycaster, config)
        values[i, idx], weights[i, idx] = vals, wts
        if a is not None:
            aux[i, idx] = a
        if c is not None:
            clipped[i, idx] = c
    return ViewSamples(tuple(v.serial for v in views), values, weights, aux, silhouettes, clipped)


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


def robust_mean(values: np.ndarray, weights: np.ndarray, config: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    """The per-texel combination of (V, M, 3) samples with (V, M) weights: (weighted mean of the luminance inliers
    (M, 3) float64, the inlier weights (V, M) float64, 0 for outliers; module docstring)."""
    lum = luminance(values)
    w = weights.astype(np.float64)
    med = weighted_median(lum, w)
    tol = np.maximum(config.inlier_rel * np.abs(med), config.inlier_abs)
    inlier = (w > 0) & (np.abs(lum - med[None]) <= tol[None])
    wi = np.where(inlier, w, 0.0)
    fused = np.einsum("vm,vmc->mc", wi, values) / np.maximum(wi.sum(axis=0), 1e-12)[:, None]
    return fused, wi


def _aux_mean(aux: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(M,) the views' extra channel averaged with their (V, M) weights (all samples, not only the inliers)."""
    has_aux = ~np.isnan(aux)
    wa = np.where(has_aux, weights.astype(np.float64), 0.0)
    return np.where(wa.sum(0) > 0, np.nansum(wa * np.nan_to_num(aux), axis=0) / np.maximum(wa.sum(0), 1e-12),
                    np.nan)


@dataclass(frozen=True)
class TextureFusion:
    """A texture fused from the views at its own size by :func:`fuse_texture`, without the per-view samples:
    ``texture`` (N, N, 3) float32 (dilated), ``weight_sum`` / ``inlier_views`` (N, N) float32, ``covered`` /
    ``geometry`` (N, N) bool, ``aux`` (N, N) float32 (NaN where no view had one) and ``surface``."""

    texture: np.ndarray
    weight_sum: np.ndarray
    inlier_views: np.ndarray
    covered: np.ndarray
    geometry: np.ndarray
    aux: np.ndarray
    surface: TexelSurface

    @property
    def size_px(self) -> int:
        return self.surface.size_px


def _combine_texels(samples: ViewSamples, config: FusionConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust per-texel combination of (V, M) view samples (module docstring): (the fused texels (M, 3) float64, the
    inlier weights (V, M) float64, the fused extra channel (M,) float64, NaN where no view had one)."""
    fused, wi = robust_mean(samples.values, samples.weights, config)
    return fused, wi, _aux_mean(samples.aux, samples.weights)


def _texel_maps(surface: TexelSurface, fused: np.ndarray, weight_sum: np.ndarray, inlier_views: np.ndarray,
                aux: np.ndarray) -> TextureFusion:
    """The per-texel results (M, ...) of :func:`_combine_texels` as (N, N) maps, the texture dilated."""
    covered = surface.to_image(np.asarray(weight_sum) > 0, fill=False)
    geometry = surface.to_image(np.ones(len(surface.rows), bool), fill=False)
    texture = dilate_fill(surface.to_image(fused.astype(np.float32, copy=False)), covered).astype(np.float32)
    return TextureFusion(texture, surface.to_image(weight_sum.astype(np.float32, copy=False)),
                         surface.to_image(inlier_views.astype(np.float32, copy=False)), covered, geometry,
                         surface.to_image(aux.astype(np.float32, copy=False), fill=np.nan), surface)  # fmt: skip


def combine(samples: ViewSamples, surface: TexelSurface, config: FusionConfig) -> FusionResult:
    """Robust per-texel combination of the view samples (module docstring) and dilation."""
    fused, wi, aux = _combine_texels(samples, config)
    maps = _texel_maps(surface, fused, wi.sum(axis=0), (wi > 0).sum(axis=0), aux)
    n_cov, n_geo = int(maps.covered.sum()), len(surface.rows)
    log.info("fusion: %d of %d layout texels covered (%.1f%%); %d views contribute", n_cov, n_geo,
             100.0 * n_cov / max(n_geo, 1), int((wi.sum(1) > 0).sum()))
    return FusionResult(**{f.name: getattr(maps, f.name) for f in fields(maps)}, inlier_weights=wi.astype(np.float32),
                        samples=samples)  # fmt: skip


def fuse(vertices_m: np.ndarray, faces: np.ndarray, uvs: np.ndarray, normals: np.ndarray, views: list[View],
         config: FusionConfig | None = None, raycaster: Raycaster | None = None,
         silhouettes: tuple[SilhouetteMap, ...] | None = None) -> FusionResult:
    """Fuse the views into an N x N UV texture (N = ``config.texture_size_px``); mesh in the cameras' world frame;
    ``silhouettes`` from :func:`view_silhouettes` (cast here when not given; ``result.samples.silhouettes`` holds
    the maps used, for :func:`fuse_texture` of the same views)."""
    cfg = config or FusionConfig()
    rc = raycaster or Raycaster(vertices_m, faces)
    surface = texel_surface(vertices_m, faces, uvs, normals, cfg.texture_size_px)
    return combine(sample_views(surface, views, rc, cfg, silhouettes), surface, cfg)


def fuse_texture(vertices_m: np.ndarray, faces: np.ndarray, uvs: np.ndarray, normals: np.ndarray, views: list[View],
                 config: FusionConfig, raycaster: Raycaster, chunk_texels: int = 1 << 18,
                 silhouettes: tuple[SilhouetteMap, ...] | None = None) -> TextureFusion:
    """The fusion of :func:`fuse` (the same projection, weights and robust combination: the same code) at
    ``config.texture_size_px``, streamed: the texels go through in chunks of ``chunk_texels``, each projected into
    every view and combined at once, so memory holds one chunk's (V, chunk, 3) samples instead of every view's
    samples of every texel (at 4096², 16 views: 50 MB instead of 3.2 GB). ``silhouettes``: the views' maps from
    :func:`view_silhouettes` — pass ``fuse(...).samples.silhouettes`` to reuse the ray casts of a fusion of the same
    views (cast here when not given)."""
    from manifests.progress import tqdm

    surface = texel_surface(vertices_m, faces, uvs, normals, config.texture_size_px)
    sils = view_silhouettes(views, raycaster, config) if silhouettes is None else silhouettes
    _checked_silhouettes(views, sils, config)
    m = len(surface.rows)
    fused = np.zeros((m, 3), np.float32)
    wsum = np.zeros(m, np.float32)
    n_in = np.zeros(m, np.float32)
    aux = np.full(m, np.nan, np.float32)
    for start in tqdm(range(0, m, chunk_texels), desc="fuse texels", unit="chunk", leave=False,
                      disable=m < 8 * chunk_texels):
        sl = slice(start, min(start + chunk_texels, m))
        f, wi, a = _combine_texels(_project(surface.points_m[sl], surface.normals[sl], views, sils, raycaster, config),
                                   config)  # fmt: skip
        fused[sl], wsum[sl], n_in[sl], aux[sl] = f, wi.sum(axis=0), (wi > 0).sum(axis=0), a
    res = _texel_maps(surface, fused, wsum, n_in, aux)
    log.info("fusion at %d²: %d of %d layout texels covered (%.1f%%), streamed in chunks of %d texels",
             surface.size_px, int(res.covered.sum()), m, 100.0 * res.covered.sum() / max(m, 1), chunk_texels)
    return res
