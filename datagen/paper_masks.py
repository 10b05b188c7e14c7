"""Face-region masks in the paper's convention (its ``align_mask_face`` files), from an image and 68 landmarks.

The paper's face masks are one smooth region: the face oval down to the jaw line, the forehead up to the
hairline (hair that falls over the forehead is outside), the ears, and the eyes, brows and lips *inside*.
Our skin mask (:mod:`datagen.face_masks`) is a landmark polygon with the eyes, brows, lips and nostrils cut
out; both are kept, as different file kinds. docs/alignment.md compares them.

How :func:`paper_face_mask` finds the region (sizes relative to the eye distance ``d`` and the eye-mouth
distance ``m`` of :mod:`datagen.face_masks`, so it works at any resolution and in-plane rotation):

1. *Certain face*: the landmark polygon of the jaw contour 0..16 (pushed out by ``jaw_grow_d · d``) closed
   through the brows 26..17, with the temples (jaw points 0/1 and 15/16) pulled towards the outer eye corners
   so that sideburns are left to step 3. Eyes, brows and lips are inside it.
2. *Candidates*: the forehead up to ``forehead_lift_m · m`` above the brows (widened by ``forehead_side_d · d``),
   the cheeks out to the silhouette (the jaw polygon widened sideways) and an ear box beside each of the
   top five jaw points (``ear_out_d · d`` outwards); everything else is outside. A person matte (MediaPipe
   selfie segmentation for photos, the render's coverage for scans, the light-stage matte for OLAT) cuts the
   candidates to the head.
3. *Skin or not*: per pixel, colour (CIE Lab of a lightly blurred image) and texture (local standard
   deviation of L) feature vectors; a Gaussian mixture learnt from the certain skin (step 1 minus the eye,
   brow, lip and nostril polygons) against a mixture learnt from what is certainly not skin (the background
   beside the head; not the brows and eyes, which resemble a forehead in shadow) plus the candidate pixels
   that the previous round called non-skin
   (a few rounds of self-training; ear pixels never train the non-skin model and get a prior in favour of
   skin, since ears are darker and redder than the face). Candidate pixels that clip (any 8-bit channel at
   ``clipped_level`` or above: specular highlights on a lit forehead, which lose the skin's colour) get
   ``clipped_prior`` in favour of skin instead of their colour's ratio. The log-likelihood ratio is smoothed and
   thresholded at 0.
4. *One smooth region*: certain face ∪ skin candidates, opened (drops hair strands), the component(s) that
   touch the certain face, closed, holes filled, smoothed by a Gaussian and re-thresholded, then feathered
   like the paper's files (:data:`datagen.face_masks.PAPER_FEATHER_PX_AT_512`).

Everything is deterministic: pixel subsets for the mixtures are drawn from a fixed seed, the mixtures are
initialised from sorted lightness. Pure numpy + cv2; :class:`PersonSegmenter` wraps the selfie-segmentation
model that ships inside the ``mediapipe`` wheel (nothing downloaded). Measured against the paper's four
``align_mask_face`` files in ``tests/test_paper_masks.py``.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from datagen.face_masks import _fill, _frame, face_polygons, feather, matte_2d, paper_feather_px
from datagen.landmarks import MediaPipeGraph, import_off_stack

log = logging.getLogger(__name__)

_SEED = 19  # pixel subsets of the colour models (fixed: the mask is a pure function of its inputs)
_SAMPLES = 8000  # pixels per mixture fit


@dataclass(frozen=True)
class PaperMaskParams:
    """Sizes relative to the eye distance d (``_d``) or the eye-mouth distance m (``_m``); dimensionless."""

    jaw_grow_d: float = 0.05
    cheek_grow_d: float = 0.15  # extra sideways growth of the candidate jaw polygon (to the silhouette)
    temple_pull: float = 0.3  # fraction of the way from jaw point 0 (16) to the outer eye corner
    brow_lift_m: float = -0.1  # top of the certain face relative to the brow landmarks
    forehead_lift_m: float = 1.25
    forehead_side_d: float = 0.3
    ear_points: int = 5
    ear_out_d: float = 0.45
    ear_prior: float = 2.5  # log-odds in favour of skin inside the ear boxes
    skin_erode_d: float = 0.03
    feature_blur_d: float = 0.007
    skin_components: int = 3
    other_components: int = 4
    self_training_rounds: int = 3
    seed_percentile: float = 2.0  # candidates below this percentile of the skin likelihood seed "not skin"
    llr_smooth_d: float = 0.02
    open_d: float = 0.05
    close_d: float = 0.08
    edge_smooth_d: float = 0.03
    clipped_level: int = 250  # 8-bit sRGB level of any channel from which a pixel counts as clipped (a highlight)
    clipped_prior: float = 10.0  # log-odds of skin given to clipped candidate pixels in place of their colour's


def _poly_mask(shape: tuple[int, int], polys: list[np.ndarray]) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    for p in polys:
        _fill(m, p, 1)
    return m


def _disk(radius_px: float) -> np.ndarray:
    k = 2 * max(1, int(round(radius_px))) + 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` (bool) with every region not connected to the image border filled."""
    flood = np.pad(mask.astype(np.uint8), 1)
    cv2.floodFill(flood, None, (0, 0), 2)
    return mask | (flood[1:-1, 1:-1] == 0)


def _gmm_component_ll(x: np.ndarray, mu: np.ndarray, cov: np.ndarray, wt: np.ndarray) -> np.ndarray:
    out = np.empty((len(x), len(wt)))
    for j in range(len(wt)):
        diff = x - mu[j]
        out[:, j] = (np.log(wt[j] + 1e-12) - 0.5 * ((diff @ np.linalg.inv(cov[j])) * diff).sum(1)
                     - 0.5 * np.linalg.slogdet(cov[j])[1])  # fmt: skip
    return out


def _gmm_fit(x: np.ndarray, k: int, iters: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A k-component full-covariance Gaussian mixture by EM, initialised from lightness-sorted slices."""
    x = np.asarray(x, np.float64)
    n, dim = x.shape
    k = max(1, min(k, n // (4 * dim)))
    ridge = np.eye(dim) * 0.5
    parts = np.array_split(np.argsort(x[:, 0], kind="stable"), k)
    mu = np.stack([x[p].mean(0) for p in parts])
    cov = np.stack([np.cov(x[p].T) + ridge for p in parts])
    wt = np.full(k, 1.0 / k)
    for _ in range(iters):
        ll = _gmm_component_ll(x, mu, cov, wt)
        r = np.exp(ll - ll.max(1, keepdims=True))
        r /= r.sum(1, keepdims=True)
        nk = r.sum(0) + 1e-9
        wt, mu = nk / n, (r.T @ x) / nk[:, None]
        for j in range(k):
            diff = x - mu[j]
            cov[j] = (r[:, j, None] * diff).T @ diff / nk[j] + ridge
    return mu, cov, wt


def _gmm_ll(x: np.ndarray, model: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    ll = _gmm_component_ll(np.asarray(x, np.float64), *model)
    top = ll.max(1)
    return top + np.log(np.exp(ll - top[:, None]).sum(1))


def _features(rgb_u8: np.ndarray, blur_px: float) -> np.ndarray:
    """(H, W, 4) float32: CIE Lab (8-bit scaling) of the blurred image and 2x the local std of L."""
    lab = cv2.cvtColor(rgb_u8, cv2.COLOR_RGB2Lab).astype(np.float32)
    lab = cv2.GaussianBlur(lab, (0, 0), max(blur_px, 0.3))
    lum = lab[..., 0]
    k = 2 * int(round(4 * max(blur_px, 0.3))) + 1
    mean = cv2.blur(lum, (k, k))
    std = np.sqrt(np.maximum(cv2.blur(lum * lum, (k, k)) - mean * mean, 0.0))
    return np.dstack([lab, 2.0 * std])


def _regions(lm: np.ndarray, shape: tuple[int, int], p: PaperMaskParams) -> dict[str, np.ndarray]:
    d, up, m = _frame(lm)
    across = np.array([-up[1], up[0]])
    if np.dot(lm[16] - lm[0], across) < 0:
        across = -across
    centre = lm[27:36].mean(0)

    def polygon(lift_m: float, side_d: float, grow_d: float, cheek_d: float) -> np.ndarray:
        brows = lm[17:27][::-1] + up * (lift_m * m)
        brows[0] += across * side_d * d
        brows[-1] -= across * side_d * d
        jaw = lm[0:17].copy()
        r = jaw - centre
        n = np.linalg.norm(r, axis=1, keepdims=True)
        lateral = np.abs(r @ across)[:, None] / np.maximum(n, 1e-9)
        jaw += r / np.maximum(n, 1e-9) * d * (grow_d + cheek_d * lateral**2)
        return np.concatenate([jaw, brows])

    core = polygon(p.brow_lift_m, 0.0, p.jaw_grow_d, 0.0)
    for j, eye, pull in ((0, 36, 1.0), (1, 36, 0.5), (16, 45, 1.0), (15, 45, 0.5)):
        core[j] += (lm[eye] - core[j]) * p.temple_pull * pull
    core_m = _poly_mask(shape, [core])
    env = _poly_mask(shape, [polygon(p.forehead_lift_m, p.forehead_side_d, p.jaw_grow_d, p.cheek_grow_d)])
    boxes = []
    n = int(p.ear_points)
    for idx, sign in ((list(range(0, n)), -1.0), (list(range(17 - n, 17)), 1.0)):
        pts = lm[idx]
        boxes.append(np.concatenate([pts, (pts + sign * across * p.ear_out_d * d)[::-1]]))
    ears = _poly_mask(shape, boxes) & (1 - core_m)
    polys = face_polygons(lm)
    holes_all = _poly_mask(shape, polys["holes"])
    return {"core": core_m, "env": env | ears, "ears": ears, "holes": holes_all,
            "d": np.float64(d)}  # fmt: skip


def paper_face_mask(
    image: np.ndarray,
    landmarks: np.ndarray,
    matte: np.ndarray | None = None,
    params: PaperMaskParams | None = None,
    feather_px: float | None = None,
) -> np.ndarray:
    """(H, W) float32 face-region mask in [0, 1], the paper's ``align_mask_face`` convention (module doc).

    ``image``: (H, W, 3) sRGB, uint8 or float in [0, 1] (the colour model reads it); ``landmarks``: (68, 2)
    iBUG points in continuous pixel coordinates; ``matte``: optional (H, W) person / foreground matte in
    [0, 1] (selfie segmentation, render coverage, light-stage matte): the region stays where it is > 0.5
    (holes filled); ``feather_px``: the soft edge (default: the paper's, 1.5 px at 512 px, scaled with the
    image height; 0 for a hard mask).
    """
    from datagen.align import check_landmarks
    from datagen.landmarks import to_uint8_rgb

    p = params or PaperMaskParams()
    lm = check_landmarks(landmarks)
    rgb = to_uint8_rgb(image)
    h, w = rgb.shape[:2]
    person = np.ones((h, w), bool)
    if matte is not None:
        person = _fill_holes(matte_2d(matte, (h, w)) > 0.5)  # dark pupils or nostrils can dip below a luminance matte's threshold
    reg = _regions(lm, (h, w), p)
    d = float(reg["d"])
    # Work in the bounding box of the candidates (plus a margin for the background samples).
    pad = int(np.ceil(0.4 * d)) + 2
    ys, xs = np.nonzero(reg["env"] | reg["core"])
    if len(ys) == 0:
        raise ValueError("the landmarks lie outside the image; no face region")
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
    win = (slice(y0, y1), slice(x0, x1))
    core, env, ears = (reg[k][win] > 0 for k in ("core", "env", "ears"))
    person_w = person[win]
    feats = _features(np.ascontiguousarray(rgb[win]), p.feature_blur_d * d)
    skin = core & (reg["holes"][win] == 0)
    skin = cv2.erode(skin.astype(np.uint8), _disk(p.skin_erode_d * d)) > 0
    near = cv2.dilate(env.astype(np.uint8), _disk(0.3 * d)) > 0
    # "not skin" starts from the background beside the head only: the brows and eyes (hair-like, but inside the
    # region in this convention) look like a forehead in shadow and made the model cut it out under side light
    other = near & ~person_w
    unc = env & person_w & ~core
    rng = np.random.default_rng(_SEED)

    def subset(x: np.ndarray) -> np.ndarray:
        return x if len(x) <= _SAMPLES else x[np.sort(rng.choice(len(x), _SAMPLES, replace=False))]

    llr = np.full(core.shape, -50.0, np.float32)
    if skin.sum() >= 50 and unc.any():
        skin_model = _gmm_fit(subset(feats[skin]), p.skin_components)
        f_unc = feats[unc]
        ll_skin = _gmm_ll(f_unc, skin_model)
        seed_ll = np.percentile(_gmm_ll(subset(feats[skin]), skin_model), p.seed_percentile)
        ear_unc = ears[unc]
        label_other = (ll_skin < seed_ll) & ~ear_unc
        for _ in range(max(1, p.self_training_rounds)):
            pool = np.concatenate([feats[other], f_unc[label_other]])
            if len(pool) < 50:
                break
            ratio = ll_skin - _gmm_ll(f_unc, _gmm_fit(subset(pool), p.other_components))
            label_other = (ratio < 0.0) & ~ear_unc
        else:
            llr[unc] = np.clip(ratio, -50.0, 50.0)
    elif skin.sum() < 50:
        log.debug("paper_face_mask: too little certain skin for a colour model; the landmark region only")
    llr[core] = 50.0
    # a specular highlight that clips the sensor has lost the skin's colour (near white, the skin model calls it
    # "other" and the forehead under a light loses a bay): its colour decides nothing, the smoothing fills in
    llr[(rgb[win].max(axis=2) >= p.clipped_level) & unc] = p.clipped_prior
    llr = cv2.GaussianBlur(llr, (0, 0), p.llr_smooth_d * d) + ears.astype(np.float32) * p.ear_prior
    out = ((llr > 0.0) & env & person_w).astype(np.uint8) | core
    out = cv2.morphologyEx(out, cv2.MORPH_OPEN, _disk(p.open_d * d)) | core
    _, comp = cv2.connectedComponents(out)
    keep = np.unique(comp[core & (out > 0)])
    out = np.isin(comp, keep[keep > 0]).astype(np.uint8)
    out = _fill_holes(cv2.morphologyEx(out, cv2.MORPH_CLOSE, _disk(p.close_d * d)) > 0).astype(np.uint8)  # eyes, mouth
    smooth = cv2.GaussianBlur(out.astype(np.float32), (0, 0), p.edge_smooth_d * d) > 0.5
    full = np.zeros((h, w), np.float32)
    full[win] = smooth
    full[~person] = 0.0
    return feather(full, paper_feather_px(h) if feather_px is None else float(feather_px))


class PersonSegmenter(MediaPipeGraph):
    """MediaPipe selfie segmentation (the general model, 256x256, inside the ``mediapipe`` 0.10.21 wheel):
    ``matte(image) -> (H, W) float32`` person probability. Use as a context manager or call ``close``."""

    what = "segmenter"

    def __init__(self) -> None:
        try:  # off the caller's stack: mediapipe's first import keeps every frame on it (landmarks.import_off_stack)
            selfie_segmentation = import_off_stack("mediapipe.python.solutions.selfie_segmentation")
        except ImportError as exc:
            raise ImportError("person segmentation needs mediapipe 0.10.21: pip install --no-deps mediapipe==0.10.21 "
                              "(see docs/alignment.md)") from exc
        super().__init__(selfie_segmentation._BINARYPB_FILE_PATH, {"model_selection": 0}, ["segmentation_mask"])

    def matte(self, image: np.ndarray) -> np.ndarray:
        rgb, res = self._process(image)
        out = np.asarray(res.segmentation_mask, np.float32)
        if out.shape != rgb.shape[:2]:
            out = cv2.resize(out, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_LINEAR)
        return np.clip(out, 0.0, 1.0)


@functools.lru_cache(maxsize=1)
def person_segmenter() -> PersonSegmenter:
    """One segmenter per process (the model loads once; its graph is deterministic for a given image)."""
    return PersonSegmenter()


def photo_face_mask(image: np.ndarray, landmarks: np.ndarray, params: PaperMaskParams | None = None) -> np.ndarray:
    """:func:`paper_face_mask` of a photo, with its person matte from :class:`PersonSegmenter`."""
    return paper_face_mask(image, landmarks, matte=person_segmenter().matte(image), params=params)
