"""Per-subject conversion and release packaging/verification (docs/nersemble_scan.md).

``build_release`` converts every selected subject into ``RELEASE/<scan_id>/`` (the toolkit's scan format via
``renderers.scan.write_scan``, plus ``coverage.png`` and ``nersemble_scan.json``) exactly like the pair engine
publishes samples: the folder is produced in ``RELEASE/.staging/<scan_id>.<pid>/`` and renamed into place once
complete (``nersemble_scan.json`` written last), so reruns skip finished subjects, shards split the subjects by
index, and a failure is recorded in ``RELEASE/failures/<scan_id>.json`` while the run goes on.
``package_release`` then writes ``manifest.parquet``, ``README.md`` and ``checksums.sha256``; ``verify_release``
checks all of it.
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from datagen.face_masks import skin_mask as landmark_skin_mask
from datagen.jobs import FAILURES_DIR, STAGING_DIR, JobConfig, JobResult, Status, failure_path, publish_staged, run_jobs
from hdri.sphere import direction_to_uv, luminance, pixel_solid_angles
from manifests import ManifestError, atomic_write, canonical_json, read_table, resolve_inside, sha256_file, write_table
from manifests.imageio import write_exr, write_png
from nersemble_scan import reader
from nersemble_scan.delight import ViewContext, make_delighter
from nersemble_scan.envfit import (
    EnvFit,
    EnvFitConfig,
    EnvFitInputs,
    env_fit_inputs,
    fit_env_albedo,
    key_direction,
    light_grid,
    transfer,
    unsaturated_weights,
)
from nersemble_scan.fusion import FusionConfig, TextureFusion, View, dilate_fill, fuse, fuse_texture
from nersemble_scan.geometry import face_frame, find_geometry, load_subject_mesh, rig_frame
from nersemble_scan.maps import (
    ResizeUpsampler,
    combine_bands,
    default_specular,
    geometry_normal_map,
    resample_signed,
)
from nersemble_scan.normal_detail import (
    NormalDetail,
    NormalDetailConfig,
    NormalInputs,
    SpecularRows,
    edge_gate,
    face_uv_jacobians,
    irradiance_gradient,
    lobe_and_gradient,
    pixel_footprint_m,
    specular_rows,
    tangent_frames,
)
from nersemble_scan.raycast import Raycaster, rasterize_uv
from nersemble_scan.select import (
    LazyLandmarks,
    Selection,
    SelectionConfig,
    frontal_serial,
    select_subjects,
    write_selection,
)
from nersemble_scan.shfit import fit_sh_albedo
from nersemble_scan.specular import (
    SpecularConfig,
    SpecularFit,
    curvature_per_m,
    fit_specular,
    fit_weights,
    footprint_spread,
    sky_and_sun,
)
from renderers.camera import camera_centre, pixel_rays, project_points
from renderers.mesh import closest_surface_points, surface_and_uv_areas
from renderers.scan import MaterialParams, Scan, SurfacePoints, load_scan, nearest_corners, write_scan

log = logging.getLogger(__name__)

RECORD_NAME = "nersemble_scan.json"
COVERAGE_NAME = "coverage.png"
PREVIEW_NAME = "diffuse_albedo_preview.png"
LIGHT_NAME = "light_env.exr"
SPECULAR_CONFIDENCE_NAME = "specular_confidence.png"
NORMAL_CONFIDENCE_NAME = "normal_confidence.png"
MANIFEST_NAME = "manifest.parquet"
README_NAME = "README.md"
CHECKSUMS_NAME = "checksums.sha256"
SELECTION_NAME = "selection.parquet"
MANIFEST_KIND = "nersemble_scan_release"
SCHEMA_VERSION = 2  # 2: views_missing, quality columns, light_fit env, diffuse albedo in EXR
DEMOGRAPHIC_COLUMNS = ("gender", "sex", "age", "age_group", "ethnicity", "skin_type", "skin_tone")
SOURCE_LICENCE = ("NeRSemble terms of use (non-commercial research only; redistribution of derived data subject to "
                  "the NeRSemble licence agreement)")


LIGHT_KINDS = ("lambertian", "reflection")
NORMALS_MODES = ("auto", "estimate", "flat")
# --normals auto (docs/nersemble_scan.md, "Normal detail", "Default"): the normal stage's data are the high-pass of
# the albedo's log shading at NormalDetailConfig.highpass_sigma_m (1.5 mm): relief narrower than that is what it
# estimates. A feature of std σ is resolved by samples no coarser than σ (its spectrum at their Nyquist frequency is
# exp(-π²/2) < 1 % of its peak); auto asks that the upper octave of the band, σ_hp / 2 to σ_hp, be resolved: the
# views' pixel footprint on the skin and the analysis texel (the stage's samples) no larger than σ_hp x this
AUTO_NORMALS_BAND_FRACTION = 0.5


@dataclass(frozen=True)
class LightJobs:
    """Which env light fit each job reads (docs/nersemble_scan.md, "A light per job"): ``"lambertian"`` (the views
    taken as Lambertian) or ``"reflection"`` (the views' GGX reflection modelled, envfit.py step 5: the cameras and
    every sample's weight passed, so a dark subject's mirrored sky is not read as sky light). ``albedo``: the
    diffuse albedo (the light fit's own, the fine texture's irradiance, the normal detail's shading, the record's
    ``light`` and ``light_env.exr``), or ``"auto"``: the reflection light where the release's k_s over its albedo on
    skin (:func:`reflection_share`, under the Lambertian light) is at least ``auto_share``, else the Lambertian
    one (:func:`settle_albedo_light`; on the v2 sunrise bench's three heads the dark one's share is 0.69, the
    others' 0.19); ``specular``: the specular stage (the light its refinement starts from and holds the
    irradiance to; the reflection light relit all three heads better). Each distinct light is fitted once, the two
    fits sharing what does not read the views (``envfit.EnvFitInputs``: the env stage of a default 192 px build
    0.70x the CPU-s of two separate fits)."""

    albedo: str = "auto"
    specular: str = "reflection"
    auto_share: float = 0.3

    def __post_init__(self) -> None:
        for job, kind, kinds in (("albedo", self.albedo, (*LIGHT_KINDS, "auto")),
                                 ("specular", self.specular, LIGHT_KINDS)):  # fmt: skip
            if kind not in kinds:
                raise ValueError(f"light for the {job} job: {kind!r}; use one of {', '.join(kinds)}")
        if (isinstance(self.auto_share, bool) or not isinstance(self.auto_share, (int, float))
                or not (math.isfinite(self.auto_share) and self.auto_share >= 0)):  # NaN: always Lambertian; < 0: always not
            raise ValueError(f"LightJobs auto_share {self.auto_share!r}: give a finite share >= 0 (default 0.3)")

    @classmethod
    def every(cls, kind: str) -> LightJobs:
        """Every job reads the light ``kind``."""
        return cls(kind, kind)


@dataclass(frozen=True)
class BuildConfig:
    texture_size_px: int = 4096  # the diffuse albedo is fused from the views at this size: the paper's 4K
    output_size_px: int | None = None  # None: the texture size (no upsampling); else resized to it (plain resampler)
    # the light fit, the specular fit and the normal detail (every stage that keeps each view's samples of each
    # texel) run on a fusion at min(texture, analysis) size; a larger texture is fused from the views at its own
    # size, streamed (fusion.fuse_texture), and divided by the irradiance at its own texels (release.fine_albedo)
    analysis_size_px: int = 1024
    # the analysis fusion reads the views box-downsampled by the largest integer factor that keeps their pixels no
    # larger than its texels on the head (analysis_view_factor): a texel sampled bilinearly in a view 3x finer reads
    # 2 x 2 of the ~9 pixels it covers (aliasing: noise and sub-texel detail); False: the views as captured
    analysis_prefilter: bool = True
    # a texture above the analysis size takes its low band from the analysis albedo and its high band (above the
    # analysis size's Nyquist frequency) from its own fusion (release.fine_albedo, maps.combine_bands) when the
    # analysis fusion read the views prefiltered (factor > 1: less noisy); False: the fine fusion's albedo whole
    fine_low_band: bool = True
    delighter: str = "none"
    delighter_path: str | None = None
    light_fit: str = "env"  # "env" (visibility-aware equirect), "sh" (order-2 SH, no visibility) or "none"
    # with light_fit env: which light each job reads (LightJobs; docs/nersemble_scan.md, "A light per job")
    light_jobs: LightJobs = field(default_factory=lambda: LightJobs())
    white_level: float = 1.0
    clean: str = "auto"
    landmark_detector: str | None = "mediapipe"  # for meshes without <pid>.landmarks.json; None = no landmarks
    texture_format: str = "exr"  # the diffuse albedo unclipped in EXR (+ a clipped PNG preview); "png" clips it
    licence: str = SOURCE_LICENCE
    min_views: int = 8
    fusion: FusionConfig = field(default_factory=FusionConfig)
    env: EnvFitConfig = field(default_factory=EnvFitConfig)
    specular: str = "estimate"  # "estimate" (specular.py; with light_fit env) or "none" (the documented default map)
    specular_config: SpecularConfig = field(default_factory=SpecularConfig)
    # "auto" (estimate where the views resolve the normal stage's band and the light fit is env, else flat: decided
    # per subject by choose_normals), "estimate" (normal_detail.py; needs light_fit env) or "flat" (the mesh's normals)
    normals: str = "auto"
    normal_config: NormalDetailConfig = field(default_factory=NormalDetailConfig)

    def __post_init__(self) -> None:
        if self.normals not in NORMALS_MODES:
            raise ValueError(f"unknown normals mode {self.normals!r}; use one of {', '.join(NORMALS_MODES)}")
        # the auto rule settles the albedo's light after the specular stage, whose resolved albedo is the other light's
        if (self.light_fit == "env" and self.specular == "estimate" and self.light_jobs.albedo == "auto"
                and self.specular_config.resolve_diffuse):  # fmt: skip
            raise ValueError("LightJobs(albedo='auto') with SpecularConfig(resolve_diffuse=True): give the albedo's "
                             "light (LightJobs albedo 'lambertian' or 'reflection') or resolve_diffuse=False")

    @property
    def analysis_px(self) -> int:
        """The size of the fusion the light, specular and normal stages work on."""
        return min(int(self.texture_size_px), int(self.analysis_size_px))


# Quality limits (docs/nersemble_scan.md, "Quality flags"): a subject beyond any of them is flagged in the manifest
# and the card. Skin texels are covered texels inside the release's skin mask.
QUALITY_LIMITS = {
    "data_residual_rel": 0.10,  # the Lambertian model leaves more than 10 % of the observations unexplained
    "skin_at_bounds_frac": 0.02,  # more than 2 % of the skin albedo at or beyond 0 or 1 in some channel
    "skin_shadow_frac": 0.25,  # more than 25 % of the skin seen only in shadow (E < 0.25 x median skin E)
}


def scan_id_for(pid: int) -> str:
    return f"nersemble_{int(pid):03d}"


def quality_record(data_residual_rel: float, albedo_skin: np.ndarray, irradiance_skin: np.ndarray | None,
                   views_used: int, min_views: int, shadow_fraction: float) -> dict[str, Any]:
    """Per-subject quality figures and the flag (``QUALITY_LIMITS``); ``albedo_skin``/``irradiance_skin`` (S, 3)
    over the covered skin texels (before clamping)."""
    n = max(len(albedo_skin), 1)
    at_bounds = float(np.any((albedo_skin <= 0.0) | (albedo_skin >= 1.0), axis=1).sum() / n)
    shadow = math.nan
    if irradiance_skin is not None and len(irradiance_skin):
        lum = luminance(irradiance_skin)
        shadow = float((lum < shadow_fraction * np.median(lum)).mean())
    q = {"data_residual_rel": float(data_residual_rel), "skin_at_bounds_frac": at_bounds, "skin_shadow_frac": shadow,
         "views_used": int(views_used)}
    reasons = [f"{k} {q[k]:.3f} > {lim}" for k, lim in QUALITY_LIMITS.items() if np.isfinite(q[k]) and q[k] > lim]
    if views_used < min_views:
        reasons.append(f"views_used {views_used} < {min_views}")
    q["flagged"] = bool(reasons)
    q["reasons"] = reasons
    q["limits"] = dict(QUALITY_LIMITS, views_used_min=min_views)
    return q


def facing_serial(cams: dict[str, reader.Camera], centre_m: np.ndarray, forward: np.ndarray) -> str:
    """The camera whose centre, seen from ``centre_m``, is closest in direction to ``forward`` (the face's +Z)."""
    best, best_cos = "", -2.0
    for s, c in cams.items():
        d = c.centre_m - centre_m
        cos = float(d @ forward / max(np.linalg.norm(d), 1e-12))
        if cos > best_cos:
            best, best_cos = s, cos
    return best


# --------------------------------------------------------------------------- one subject


def _read_views(src, frame: int, cams: dict[str, reader.Camera],
                ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, str]]:
    """(linear images, their clipped-pixel masks (``reader.read_frame_clipped``), serial -> why it was left out)."""
    images, clipped, failed = {}, {}, {}
    for serial, cam in cams.items():
        try:
            images[serial], clipped[serial] = reader.read_frame_clipped(src, frame, cam)
        except reader.NersembleError as exc:  # a truncated or missing download: leave the camera out
            failed[serial] = str(exc)
            log.warning("participant %03d: camera %s left out: %s", src.pid, serial, exc)
    return images, clipped, failed


def _landmarks(rc: Raycaster, mesh, cams: dict[str, reader.Camera], images: dict[str, np.ndarray], serial: str,
               detector: str) -> SurfacePoints | None:
    lm2d = LazyLandmarks(detector)(images[serial])
    if lm2d is None:
        return None
    cam, img = cams[serial], images[serial]
    return lift_landmarks(rc, mesh, cam.K_for(img.shape[1], img.shape[0]), cam.world_to_camera, lm2d)


# --------------------------------------------------------------------------- the stages of one subject
#
# convert_subject = open_capture -> load_geometry -> find_landmarks -> scan_frame -> fuse_views -> choose_normals
#                   -> fit_light -> estimate_specular -> settle_albedo_light -> fuse_fine -> assemble_maps (estimate_normal_map)
#                   -> write_subject
# Each stage takes the earlier stages' frozen results and returns its own (docs/nersemble_scan.md, "Conversion per
# subject").


@dataclass(frozen=True)
class Capture:
    """The subject's readable views at the selected frame: ``cams``/``images`` by serial (the cameras used),
    ``all_cams`` every calibrated camera, ``missing`` serial -> why it was left out, ``clipped`` serial -> (H, W)
    bool, the pixels clipped in the encoded values (``reader.read_frame_clipped``; a view without one: none known)."""

    all_cams: dict[str, reader.Camera]
    cams: dict[str, reader.Camera]
    images: dict[str, np.ndarray]
    missing: dict[str, str]
    clipped: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class SubjectGeometry:
    """The cleaned/unwrapped mesh (NeRSemble world frame), its source-vertex positions and the ray caster."""

    path: Path
    mesh: Any  # geometry.SubjectMesh
    src_pos: np.ndarray  # (n_source_vertices, 3)
    rc: Raycaster


@dataclass(frozen=True)
class Landmarks:
    """68 source-vertex ids (None: no landmarks), their world positions and how they were found; detected ones are
    also points on the mesh's triangles (``surface``: face ids into ``SubjectGeometry.mesh.faces``, which are the
    written OBJ's triangles in order), ``points_m`` then being those points and ``ids`` their nearest corners."""

    ids: np.ndarray | None
    points_m: np.ndarray | None
    note: str
    surface: SurfacePoints | None = None


@dataclass(frozen=True)
class ScanFrame:
    world_to_scan: np.ndarray  # (4, 4)
    note: str


@dataclass(frozen=True)
class FusedViews:
    """The delit views the analysis fusion read (``views``), the fused texture (``fusion.FusionResult``, at the
    analysis size) and the skin mask in UV (``skin_uv`` (N, N)) and per texel of the surface (``skin_m`` (M,));
    ``fine`` the texture fused from the views at the texture size when that is larger (``fusion.TextureFusion``,
    by :func:`fuse_fine`, after the specular stage: its peak memory is not added to the fine fusion's), else None;
    ``source_views`` the delit views as captured until then (None once fused or when not needed)."""

    views: list[View]
    fused: Any  # fusion.FusionResult
    delighter: str
    skin_uv: np.ndarray
    skin_m: np.ndarray
    fine: TextureFusion | None = None
    fine_skin_uv: np.ndarray | None = None  # the skin mask at the fine texture's size
    source_views: list[View] | None = None
    # set by fuse_fine: the analysis fusion read other views than the fine one (box-downsampled: analysis_prefilter)
    analysis_prefiltered: bool = False


@dataclass(frozen=True)
class LightFit:
    """The global light fit: per texel albedo (M, 3) and irradiance (M, 3, or None), the data residual, the
    record's ``light`` entry, the light map (env fit) and the env fit itself (None for sh/none). ``sun_transfer``
    (M,) float32: the point sun's ``V max(0, n·ω)`` at the analysis texels (ray-tested once, by the env fit:
    ``EnvFit.sun_transfer``; the specular, normal-detail and fine-albedo stages reuse it), None without a sun or
    when no stage needs it."""

    albedo_m: np.ndarray
    irradiance: np.ndarray | None
    residual: float
    light: dict[str, Any]
    light_map: np.ndarray | None
    efit: EnvFit | None
    env_cfg: EnvFitConfig | None
    sun_transfer: np.ndarray | None = None
    # the env fit the specular stage reads (LightJobs.specular) where it is not ``efit`` (the albedo's), else None
    specular_efit: EnvFit | None = None
    # the env fits' shared inputs (release.env_inputs), kept only while settle_albedo_light may fit another light
    env_inputs: EnvFitInputs | None = None

    @property
    def specular_light(self) -> EnvFit | None:
        """The env fit the specular stage reads (``BuildConfig.light_jobs``), None without an env fit."""
        return self.efit if self.specular_efit is None else self.specular_efit

    @property
    def specular_sun_transfer(self) -> np.ndarray | None:
        """(M,) the specular light's sun transfer at the analysis texels (its own ray tests), as ``sun_transfer``."""
        if self.specular_efit is None or self.sun_transfer is None:
            return self.sun_transfer
        return self.specular_efit.sun_transfer


@dataclass(frozen=True)
class SpecularResult:
    """The specular fit (None: the default map) and the diffuse albedo per texel it leaves (M, 3); with a fit, what
    it was fitted on, for the normal detail's highlight rows: the views' ``centres`` (V, 3, world, in the samples'
    order), ``focal_px`` (V,) and the texels' ``curvature`` (M,) of the footprint spread (None without
    ``SpecularConfig.footprint``), the samples' ``weights`` (V, M) with saturated samples dropped."""

    fit: SpecularFit | None
    albedo_m: np.ndarray
    centres: np.ndarray | None = None
    focal_px: np.ndarray | None = None
    curvature: np.ndarray | None = None
    weights: np.ndarray | None = None


@dataclass(frozen=True)
class NormalMap:
    """A tangent-space normal map at the output size (``image`` (size, size, 3)) and the record's description; an
    estimated one also brings its ``confidence`` (size, size) in [0, 1], the diffuse albedo per texel (M, 3) with
    the shading the detail explains taken out (``albedo_m``) and its record entry (``record``)."""

    image: np.ndarray
    note: str
    confidence: np.ndarray | None = None
    albedo_m: np.ndarray | None = None
    record: dict[str, Any] | None = None


@dataclass(frozen=True)
class ReleaseMaps:
    """Everything ``write_subject`` writes besides the mesh: maps at the output size and the quality record."""

    size: int
    upsampler: Any  # maps.Upsampler
    diffuse: np.ndarray
    specular: np.ndarray
    normal: NormalMap
    skin: np.ndarray
    material: MaterialParams
    quality: dict[str, Any]


def open_capture(root: Path, sel: Selection, min_views: int) -> Capture:
    """Read the selected frame of every camera whose images are present; fewer than ``min_views`` is an error."""
    src = reader.open_sequence(root, sel.pid, sel.sequence)
    present = set(sel.available_serials() or src.serials(sel.frame))
    all_cams = reader.read_cameras(root, sel.pid, sel.sequence)
    missing = {s: "no images (partial download)" for s in all_cams if s not in present}
    images, clipped, failed = _read_views(src, sel.frame, {s: c for s, c in all_cams.items() if s in present})
    missing.update(failed)
    cams = {s: all_cams[s] for s in images}
    if len(cams) < min_views:
        raise reader.NersembleError(f"participant {sel.pid:03d}: only {len(cams)} readable views in {sel.sequence} "
                                    f"(< min views {min_views}); left out: {sorted(missing)}")
    n_clip = {s: int(c.sum()) for s, c in clipped.items() if c.any()}
    if n_clip:
        log.info("participant %03d: pixels clipped in the encoded values (>= %d/255) per view: %s", sel.pid,
                 reader.CLIPPED_CODE, n_clip)
    return Capture(all_cams, cams, images, missing, clipped)


def load_geometry(geometry_dir: Path, pid: int, clean: str) -> SubjectGeometry:
    mesh_path = find_geometry(geometry_dir, pid)
    mesh = load_subject_mesh(mesh_path, clean=clean)
    n_src = int(mesh.source_vertex_ids.max()) + 1
    src_pos = np.zeros((n_src, 3))
    src_pos[mesh.source_vertex_ids] = mesh.vertices_m
    return SubjectGeometry(mesh_path, mesh, src_pos, Raycaster(mesh.vertices_m, mesh.faces))


def find_landmarks(geo: SubjectGeometry, cap: Capture, pid: int, detector: str | None) -> Landmarks:
    """From the geometry's landmarks.json, else detected in the frontal camera (again in the camera the face looks
    at when that is another one) and lifted to the mesh."""
    mesh, rc, cams, images = geo.mesh, geo.rc, cap.cams, cap.images
    landmark_ids, landmark_note, surface = mesh.landmarks68, "from the geometry's landmarks.json", None
    if landmark_ids is None and detector:
        serial = frontal_serial(cams)
        surface = _landmarks(rc, mesh, cams, images, serial, detector)
        if surface is not None:  # detect again in the camera the face actually looks at
            frame = face_frame(surface.interpolate(mesh.vertices_m, mesh.faces), mesh.vertices_m)
            facing = facing_serial(cams, -frame[:3, :3].T @ frame[:3, 3], frame[2, :3])
            if facing != serial:
                again = _landmarks(rc, mesh, cams, images, facing, detector)
                if again is not None:
                    surface, serial = again, facing
        landmark_note = (f"detected ({detector}) in camera {serial} and lifted to the mesh by ray casting (points on "
                         "its triangles: scan.json landmarks68_surface)"
                         if surface is not None else f"none ({detector} found no face in {serial})")
        if surface is None:
            log.warning("participant %03d: no landmarks (%s)", pid, landmark_note)
        else:  # the vertex ids that go with the surface points: each point's nearest triangle corner
            landmark_ids = mesh.source_vertex_ids[nearest_corners(mesh.vertices_m, mesh.faces, surface)]
    elif landmark_ids is None:
        landmark_note = "none (no landmarks.json, no detector)"
    if surface is not None:
        return Landmarks(landmark_ids, surface.interpolate(mesh.vertices_m, mesh.faces), landmark_note, surface)
    lm3d = None if landmark_ids is None else geo.src_pos[landmark_ids]
    return Landmarks(landmark_ids, lm3d, landmark_note)


def scan_frame(geo: SubjectGeometry, lms: Landmarks, cams: dict[str, reader.Camera]) -> ScanFrame:
    """World -> scan frame from the landmarks, else from the rig (mean camera up)."""
    vertices = geo.mesh.vertices_m
    if lms.points_m is not None:
        return ScanFrame(face_frame(lms.points_m, vertices), "landmarks (eye to eye, mouth to eyes)")
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    to_scan = rig_frame(np.stack([c.centre_m for c in cams.values()]),
                        np.stack([-c.world_to_camera[1, :3] for c in cams.values()]), centre)
    return ScanFrame(to_scan, "rig (mean camera up; no landmarks)")


def layout_texel_m(mesh, size_px: int) -> float:
    """A texel of the ``size_px``² UV layout on the mesh, in metres: sqrt of the mesh's area per texel of its UV
    area."""
    area, uv_area = surface_and_uv_areas(mesh.vertices_m, mesh.uvs, mesh.faces, mesh.faces)
    return math.sqrt(area / max(uv_area * size_px**2, 1e-30))


def analysis_view_factor(mesh, cams: dict[str, reader.Camera], images: dict[str, np.ndarray], size_px: int) -> int:
    """The largest integer ``f`` with ``f`` x the views' pixel on the head (median over views of distance to the
    head's centre / focal length) no larger than a texel of the ``size_px``² layout (sqrt of the mesh's area per
    texel of its UV area), at least 1: the box-downsampling factor of the views for the analysis fusion."""
    v = mesh.vertices_m
    texel_m = layout_texel_m(mesh, size_px)
    centre = 0.5 * (v.min(0) + v.max(0))
    pixel_m = []
    for serial, cam in cams.items():
        h, w = images[serial].shape[:2]
        k = cam.K_for(w, h)
        pixel_m.append(float(np.linalg.norm(cam.centre_m - centre)) / (0.5 * float(k[0, 0] + k[1, 1])))
    return max(1, int(math.floor(texel_m / float(np.median(pixel_m)) + 1e-6)))


def box_downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """(H // f, W // f, ...) means of ``f`` x ``f`` pixel blocks (the last rows / columns that do not fill a block
    are dropped, so continuous pixel coordinates scale exactly by 1 / f: ``K' = diag(1/f, 1/f, 1) K``)."""
    if factor == 1:
        return image
    h, w = image.shape[0] // factor, image.shape[1] // factor
    x = np.asarray(image[: h * factor, : w * factor], np.float32)
    return x.reshape(h, factor, w, factor, *x.shape[2:]).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def box_any(mask: np.ndarray, factor: int) -> np.ndarray:
    """(H // f, W // f) bool: the ``f`` x ``f`` pixel blocks of an (H, W) mask with any pixel set (the blocks of
    :func:`box_downsample`: a downsampled pixel that mixes a clipped one is clipped)."""
    m = np.asarray(mask, bool)
    if factor == 1:
        return m
    h, w = m.shape[0] // factor, m.shape[1] // factor
    return m[: h * factor, : w * factor].reshape(h, factor, w, factor).any(axis=(1, 3))


def fuse_views(cap: Capture, geo: SubjectGeometry, lms: Landmarks, sel: Selection, cfg: BuildConfig) -> FusedViews:
    """Delight every view, fuse them into the texture and the per-view landmark skin masks into the UV skin mask: at
    the analysis size with every view's samples (for the light, specular and normal stages) and, when the texture
    is larger, again at the texture size by :func:`fuse_fine` (a later stage). The analysis fusion reads the views
    box-downsampled by :func:`analysis_view_factor` (``BuildConfig.analysis_prefilter``; ``FusedViews.views`` are
    those), the fine fusion the views as captured (``FusedViews.source_views`` until then)."""
    fcfg = replace(cfg.fusion, texture_size_px=cfg.analysis_px)
    delighter = make_delighter(cfg.delighter, cfg.delighter_path)
    mesh = geo.mesh
    n = cfg.analysis_px
    factor = analysis_view_factor(mesh, cap.cams, cap.images, n) if cfg.analysis_prefilter else 1
    if factor > 1:
        log.info("participant %03d: the analysis fusion (%d²) reads the views box-downsampled %dx", sel.pid, n, factor)
        log.debug("participant %03d: the analysis fusion's silhouette margin (%g px) is in the downsampled views' "
                  "pixels: %g px of the views as captured", sel.pid, cfg.fusion.silhouette_margin_px,
                  factor * cfg.fusion.silhouette_margin_px)  # fmt: skip
    views, analysis_views = [], []
    for serial, cam in cap.cams.items():
        image = cap.images[serial]
        h, w = image.shape[:2]
        k = cam.K_for(w, h)
        lm2d = None if lms.points_m is None else project_points(k, cam.world_to_camera, lms.points_m)[0]
        pred, mask = delighter(image, ViewContext(sel.pid, serial, lm2d))
        skin = None if lm2d is None else landmark_skin_mask(lm2d, (h, w))
        clipped = cap.clipped.get(serial)
        views.append(View(serial, pred, k, cam.world_to_camera, mask, skin, clipped))
        if factor > 1:
            k_a = np.diag([1.0 / factor, 1.0 / factor, 1.0]) @ k
            skin_a = None if lm2d is None else landmark_skin_mask(lm2d / factor, (h // factor, w // factor))
            analysis_views.append(View(serial, box_downsample(pred, factor), k_a, cam.world_to_camera,
                                       None if mask is None else box_downsample(mask, factor), skin_a,
                                       None if clipped is None else box_any(clipped, factor)))
    if factor == 1:
        analysis_views = views
    fused = fuse(mesh.vertices_m, mesh.faces, mesh.uvs, mesh.normals, analysis_views, fcfg, geo.rc)
    skin_uv = np.nan_to_num(fused.aux, nan=0.0) if lms.points_m is not None else np.ones((n, n), np.float32)
    return FusedViews(analysis_views, fused, delighter.name, skin_uv, skin_uv[fused.surface.rows, fused.surface.cols],
                      source_views=views if cfg.texture_size_px > n else None)


def fuse_fine(fv: FusedViews, geo: SubjectGeometry, lms: Landmarks, cfg: BuildConfig) -> FusedViews:
    """The texture fused from the views as captured at the texture size when it is larger than the analysis size
    (``fusion.fuse_texture``, streamed; the fused skin mask at that size too); else ``fv`` as it is. Run after the
    specular stage, so that stage's copies of the analysis samples and the 4096² texel surface are never held at
    once (docs/nersemble_scan.md, "The paper's 4K")."""
    if fv.source_views is None:
        return fv
    mesh = geo.mesh
    # the analysis fusion's silhouette casts are reused when it read the same views (no prefilter); a prefiltered
    # analysis view's distances are in its own, smaller pixels, so the source views are cast again
    shared = fv.fused.samples.silhouettes if fv.views is fv.source_views else None
    fine = fuse_texture(mesh.vertices_m, mesh.faces, mesh.uvs, mesh.normals, fv.source_views,
                        replace(cfg.fusion, texture_size_px=cfg.texture_size_px), geo.rc, silhouettes=shared)
    fine_skin = (np.nan_to_num(fine.aux, nan=0.0) if lms.points_m is not None else np.ones_like(fine.weight_sum))
    return replace(fv, fine=fine, fine_skin_uv=fine_skin, source_views=None,
                   analysis_prefiltered=fv.views is not fv.source_views)  # fmt: skip


def camera_centres(fv: FusedViews) -> np.ndarray:
    """(V, 3) world-frame camera centres in the order of the fusion's samples (``fused.samples.serials``)."""
    by_serial = {v.serial: camera_centre(v.world_to_camera) for v in fv.views}
    return np.stack([by_serial[serial] for serial in fv.fused.samples.serials])


def fit_light(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, cfg: BuildConfig) -> LightFit:
    """The global light (``cfg.light_fit``: env, sh or none) and the albedo under it. With the env fit, the light of
    each job (``cfg.light_jobs``): the albedo's in the fit's own fields, the specular stage's in ``specular_efit``
    when it is the other one (both fitted; without the specular stage only the albedo's)."""
    fused, skin_m, to_scan = fv.fused, fv.skin_m, frame.world_to_scan
    s = fused.surface
    normals_scan = s.normals @ to_scan[:3, :3].T
    light: dict[str, Any] = {"model": cfg.light_fit}
    fit_w = fused.weight_sum[s.rows, s.cols] * (skin_m > 0.5)
    if fit_w.sum() <= 0:
        fit_w = fused.weight_sum[s.rows, s.cols]
    if cfg.light_fit == "env":
        jobs = cfg.light_jobs
        albedo_kind = jobs.albedo if jobs.albedo != "auto" else "lambertian"  # auto: settled by settle_albedo_light
        kinds = tuple(dict.fromkeys((albedo_kind, jobs.specular) if cfg.specular == "estimate" else (albedo_kind,)))
        shared = env_inputs(fv, geo, frame, cfg)  # what the kinds compute alike: ray tests and the sun, once
        fits = {kind: env_light(fv, geo, frame, cfg, kind, shared) for kind in kinds}  # no specular stage: one light
        spec_efit = fits[jobs.specular] if cfg.specular == "estimate" and jobs.specular != albedo_kind else None
        later = jobs.albedo == "auto" and "reflection" not in fits  # settle_albedo_light may fit it: keep the inputs
        return _env_light_fit(fits[albedo_kind], albedo_kind, spec_efit, jobs.specular, cfg,
                              kept_inputs=shared if later else None)
    if cfg.light_fit == "sh":
        fit = fit_sh_albedo(fused.texture[s.rows, s.cols], normals_scan, fit_w, fused.samples.values,
                            fused.inlier_weights, white_level=cfg.white_level)
        light.update(fit.to_json())
        return LightFit(fit.albedo, fit.irradiance, fit.data_rel, light, None, None, None)
    if cfg.light_fit == "none":
        light["note"] = "no light fit: albedo = fused image / white_level (uniform white light assumed)"
        return LightFit(fused.texture[s.rows, s.cols] / np.float32(cfg.white_level), None, math.nan, light, None,
                        None, None)
    raise ValueError(f"unknown light fit {cfg.light_fit!r}; use env, sh or none")


def _env_fit_args(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, cfg: BuildConfig) -> tuple:
    """The env fit's arguments that do not depend on the kind of light: ``(rc, points, normals, world → scan
    rotation, fused texture, fit weights)`` at the analysis texels and its config."""
    fused, s = fv.fused, fv.fused.surface
    env_cfg = replace(cfg.env, white_level=cfg.white_level)
    # the light fit sees the whole covered head: the landmark skin mask is the inner face, and without the sides,
    # the top and the jaw line the light from behind and below is extrapolated (docs/nersemble_scan.md, step 5)
    env_w = fused.weight_sum[s.rows, s.cols] * np.where(fv.skin_m > 0.5, 1.0, env_cfg.outside_skin_weight)
    return (geo.rc, s.points_m, s.normals, frame.world_to_scan[:3, :3], fused.texture[s.rows, s.cols], env_w), env_cfg


def env_inputs(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, cfg: BuildConfig) -> EnvFitInputs:
    """What every kind of :func:`env_light` of this subject computes alike (``envfit.env_fit_inputs``: the fitted
    texels' ray tests, the sun, the irradiance pass's ray tests), computed once."""
    args, env_cfg = _env_fit_args(fv, geo, frame, cfg)
    return env_fit_inputs(*args, env_cfg)


def matching_env_inputs(inputs: EnvFitInputs | None, fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame,
                        cfg: BuildConfig) -> EnvFitInputs | None:
    """``inputs`` where they are this subject's :func:`env_inputs` under ``cfg`` now (``EnvFitInputs.mismatches``
    empty: the same raycaster, texel arrays, frame and env config), else None: the fit computes its own (a settle
    under another config, geometry, frame or fused views refits rather than failing)."""
    if inputs is None:
        return None
    args, env_cfg = _env_fit_args(fv, geo, frame, cfg)
    bad = inputs.mismatches(*args, env_cfg)
    if bad:
        log.info("the kept env fit inputs were built from other %s: the fit computes its own", ", ".join(bad))
        return None
    return inputs


def env_light(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, cfg: BuildConfig, kind: str,
              inputs: EnvFitInputs | None = None) -> EnvFit:
    """The env light fit and the albedo under it (envfit.py), ``kind`` "lambertian" or "reflection" (the views'
    reflection modelled: their centres in the samples' order and every sample's weight passed); ``inputs``: this
    subject's :func:`env_inputs` (None: computed by the fit)."""
    fused = fv.fused
    centres = sample_w = None
    if kind == "reflection":
        centres, sample_w = camera_centres(fv), fused.samples.weights
    elif kind != "lambertian":
        raise ValueError(f"unknown light {kind!r}; use one of {', '.join(LIGHT_KINDS)}")
    args, env_cfg = _env_fit_args(fv, geo, frame, cfg)
    return fit_env_albedo(*args, fused.samples.values, fused.inlier_weights, env_cfg, cam_centres=centres,
                          sample_weights=sample_w, inputs=inputs)


def _env_light_fit(efit: EnvFit, kind: str, spec_efit: EnvFit | None, spec_kind: str, cfg: BuildConfig,
                   choice: dict[str, Any] | None = None, kept_inputs: EnvFitInputs | None = None) -> LightFit:
    """The ``LightFit`` of the albedo's env fit ``efit`` (of ``kind``) and, where the specular stage reads another,
    ``spec_efit``; both recorded in its ``light`` entry (with the auto rule's ``choice``); ``kept_inputs`` (the
    subject's :func:`env_inputs`) kept for a later fit (``LightFit.env_inputs``)."""
    light: dict[str, Any] = {"model": "env", **efit.to_json(), **_reflection_entry(efit, kind)}
    key = efit.sun_direction if efit.sun_direction is not None else key_direction(efit.light)
    light["key_light_scan"] = [float(x) for x in key]
    light["note"] = "visibility by ray tests; interreflection ignored"
    if choice is not None:
        light["albedo_light"] = choice
    if spec_efit is not None:  # the specular stage's own light, recorded beside the albedo's
        light["specular_stage"] = {**spec_efit.to_json(), **_reflection_entry(spec_efit, spec_kind),
                                   "note": "the light the specular stage starts from (not in light_env.exr)"}
    # the sun's ray tests kept for the stages that read them; an unresolved --normals auto (a direct stage call,
    # not convert_subject's choose_normals) may resolve to estimate: kept too, never the wrong branch
    needs_sun = cfg.texture_size_px > cfg.analysis_px or cfg.specular == "estimate" or cfg.normals != "flat"
    t_sun = efit.sun_transfer if needs_sun else None  # the env fit's own ray tests of the sun, kept
    return LightFit(efit.albedo, efit.irradiance, efit.data_rel, light, efit.light, efit,
                    replace(cfg.env, white_level=cfg.white_level), t_sun, spec_efit, kept_inputs)


def _reflection_entry(efit: EnvFit, kind: str) -> dict[str, Any]:
    """The record's ``reflection_modelled``: what the fit did (its k_s estimated), not the kind asked: the
    reflection light with ``EnvFitConfig.specular`` off is a Lambertian fit (review19), noted."""
    modelled = efit.specular_rgb is not None
    if kind == "reflection" and not modelled:
        return {"reflection_modelled": False, "reflection_note": "asked, not modelled (EnvFitConfig.specular off)"}
    return {"reflection_modelled": modelled}


def reflection_share(lf: LightFit, spec: SpecularResult, fv: FusedViews, cfg: BuildConfig) -> float:
    """The release's specular level against its albedo on the covered skin: median k_s (the specular stage's map;
    without one the default ``MaterialParams().specular_f0``) over the median albedo luminance under the light fit
    (``LightJobs.auto_share``'s measure: the share of the views' signal a Lambertian light fit takes for sky light
    grows with it)."""
    s = fv.fused.surface
    skin = fv.fused.covered[s.rows, s.cols] & (fv.skin_m > 0.5)
    if not skin.any():
        skin = fv.fused.covered[s.rows, s.cols]
    if not skin.any():  # nothing covered: no measure (settle_albedo_light keeps the Lambertian light, warned)
        return math.nan
    k_s = (float(np.median(spec.fit.k_s[skin])) if spec.fit is not None
           else float(MaterialParams().specular_f0))  # fmt: skip
    return k_s / max(float(np.median(luminance(lf.albedo_m[skin]))), 1e-6)


def settle_albedo_light(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, lf: LightFit, spec: SpecularResult,
                        cfg: BuildConfig) -> tuple[LightFit, SpecularResult]:
    """``LightJobs.albedo == "auto"`` (env fit): the albedo on the reflection-modelled light where the release's
    specular level is a large share of its albedo (:func:`reflection_share` ≥ ``auto_share``: a dark head, whose
    mirrored sky a Lambertian fit takes for sky light and whose albedo then keeps the sun's shading), else on the
    Lambertian light it was fitted with (:func:`fit_light`); the choice recorded (``light.albedo_light``). The
    specular stage's result is kept (its light is ``LightJobs.specular``'s either way); its diffuse albedo follows
    the chosen light. Other jobs: returned as given."""
    jobs = cfg.light_jobs
    if jobs.albedo != "auto" or lf.efit is None:
        return lf, spec
    share = reflection_share(lf, spec, fv, cfg)
    if not math.isfinite(share):
        log.warning("the auto albedo light has no k_s / albedo share (%s: no covered skin texels?): the albedo stays "
                    "on the Lambertian light", share)
    kind = "reflection" if share >= jobs.auto_share else "lambertian"
    choice = {"rule": "auto", "k_s_over_albedo": share, "threshold": jobs.auto_share, "chosen": kind,
              "k_s_from": "specular stage" if spec.fit is not None else "default specular_f0"}
    spec_efit = lf.specular_light if cfg.specular == "estimate" else None
    if kind == "lambertian":
        return _env_light_fit(lf.efit, kind, lf.specular_efit, jobs.specular, cfg, choice), spec
    reuse = spec_efit is not None and jobs.specular == "reflection"  # the specular stage's light is the one
    efit = spec_efit if reuse else env_light(fv, geo, frame, cfg, kind,
                                             matching_env_inputs(lf.env_inputs, fv, geo, frame, cfg))
    out = _env_light_fit(efit, kind, None if reuse else spec_efit, jobs.specular, cfg, choice)
    return out, replace(spec, albedo_m=out.albedo_m)


def sun_transfer(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, efit: EnvFit, to_scan_rot: np.ndarray,
                 offset_m: float, chunk: int = 1 << 18) -> np.ndarray | None:
    """(M,) float32 ``V(x, ω_sun) max(0, n·ω_sun)`` of the env fit's point sun at world-frame texels (ray tests by
    chunks of ``chunk`` texels), None without a sun: what ``envfit.transfer`` gives for the sun's direction."""
    if efit.sun_direction is None:
        return None
    sun_w = (np.asarray(efit.sun_direction, np.float64) @ np.asarray(to_scan_rot, np.float64))[None]
    out = np.zeros(len(points_m), np.float32)
    for start in range(0, len(points_m), chunk):
        sl = slice(start, start + chunk)
        out[sl] = transfer(rc, points_m[sl], normals[sl], sun_w, np.ones(1), offset_m)[:, 0]
    return out


def estimate_specular(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, lf: LightFit,
                      cfg: BuildConfig) -> SpecularResult:
    """Specular k_s and roughness under the fitted light (specular.py; ``--specular estimate`` with the env fit),
    lobe widened by each view's pixel footprint (``SpecularConfig.footprint``). The diffuse albedo stays the light
    fit's (its luminance inliers already drop the views that see a highlight; re-solving it with the fitted lobe
    removed relit worse, docs/nersemble_scan.md "Specular estimation") unless ``SpecularConfig.resolve_diffuse``
    (then texels seen by fewer than two views keep the env fit's albedo). Otherwise the default map."""
    if cfg.specular != "estimate" or lf.efit is None or lf.env_cfg is None:
        return SpecularResult(None, lf.albedo_m)
    fused, efit, s = fv.fused, lf.specular_light, fv.fused.surface  # the specular job's light (LightJobs)
    centres = camera_centres(fv)
    focal = {v.serial: 0.5 * float(v.K[0, 0] + v.K[1, 1]) for v in fv.views}
    focal_px = curvature = None
    if cfg.specular_config.footprint:
        focal_px = np.array([focal[serial] for serial in fused.samples.serials])
        curvature = curvature_per_m(s.points_m, s.normals, s.rows, s.cols, s.size_px)
    skin = fused.covered[s.rows, s.cols] & (fv.skin_m > 0.5)
    # a saturated sample (some channel at the sensor's top in the corrected linear values) cuts its highlight: not an
    # observation of the lobe (out of the normal stage's highlight rows); those clipped in the encoded ones before
    # the colour calibration go to the fit, which keeps, drops or censors them (SpecularConfig.clipped; censored:
    # those at the linear top too, specular.fit_weights)
    clip = fused.samples.clipped
    weights = unsaturated_weights(fused.samples.values, fused.samples.weights,
                                  clipped=clip if cfg.specular_config.clipped == "drop" else None)
    if clip is not None:
        log.info("specular fit: %d of %d skin samples clipped in the encoded values (%s)",
                 int(np.count_nonzero(clip[:, skin] & (fused.samples.weights[:, skin] > 0))),
                 int(np.count_nonzero(fused.samples.weights[:, skin] > 0)), cfg.specular_config.clipped)
    # the light fit's sun ray tests stand for the lobe's only when both offset their rays from the surface alike
    same_offset = cfg.specular_config.normal_offset_m == lf.env_cfg.normal_offset_m
    fit_w = fit_weights(fused.samples.values, fused.samples.weights, clip, cfg.specular_config.clipped)
    spec = fit_specular(geo.rc, s.points_m, s.normals, centres, fused.samples.values, fit_w, efit,
                        frame.world_to_scan[:3, :3], lf.env_cfg.height_px, skin, s.rows, s.cols, cfg.analysis_px,
                        cfg.specular_config, focal_px, curvature=curvature,
                        sun_transfer=lf.specular_sun_transfer if same_offset else None, clipped=clip)
    albedo_m = lf.albedo_m
    if cfg.specular_config.resolve_diffuse:  # else the light fit's albedo (its inliers already drop the highlights)
        irr = lf.efit.irradiance  # the albedo job's light
        floor = 0.02 * np.mean(irr[skin], axis=0, keepdims=True) if skin.any() else 1e-6
        rho = math.pi * spec.diffuse_radiance / np.maximum(irr, floor)
        seen = (weights > 0).sum(0) >= 2
        albedo_m = np.where(seen[:, None], rho, lf.efit.albedo)
    return SpecularResult(spec, albedo_m, centres, focal_px, curvature, weights)


def _cells_without_sun(efit: EnvFit) -> np.ndarray:
    """(J, 3) the fitted light's cells with the point sun taken out of its cell (``efit.light`` holds it there)."""
    cells = np.asarray(efit.light, np.float64).copy()
    if efit.sun_direction is not None:
        h = cells.shape[0]
        u, v = direction_to_uv(efit.sun_direction)
        j, i = min(int(v * h), h - 1), min(int(u * 2 * h), 2 * h - 1)
        cells[j, i] -= efit.sun_rgb / pixel_solid_angles(h, 2 * h)[j]
    return np.maximum(cells, 0.0).reshape(-1, 3)


def tangent_gradients(t_cells: np.ndarray, cos: np.ndarray, cells_rgb: np.ndarray, dirs: np.ndarray,
                      t_vec: np.ndarray, b_vec: np.ndarray,
                      sun: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ĝ = ∇_n E / E in the tangent frame for c texels (``normal_detail.irradiance_gradient``): of the light's
    luminance (c, 2) and of each colour channel (c, 3, 2), and whether the sun reaches each texel (c,) bool.
    ``t_cells`` / ``cos`` (c, J): the cells' transfer and cosines, ``cells_rgb`` (J, 3) radiance, ``dirs`` (J, 3),
    ``t_vec`` / ``b_vec`` (c, 3) the tangent frame; ``sun``: (transfer (c, 1), cosine (c, 1), direction (1, 3),
    irradiance rgb (3,)) or None."""
    cells_rgb = np.asarray(cells_rgb, np.float64)
    e, g = irradiance_gradient(t_cells, cos, luminance(cells_rgb), dirs)
    e_c, g_c = irradiance_gradient(t_cells, cos, cells_rgb, dirs)  # (c, 3), (c, 3, 3)
    sun_seen = np.zeros(len(e), bool)
    if sun is not None:
        t_sun, cos_sun, sun_dir, sun_rgb = sun
        e_s, g_s = irradiance_gradient(t_sun, cos_sun, np.array([float(luminance(sun_rgb))]), sun_dir)
        e_cs, g_cs = irradiance_gradient(t_sun, cos_sun, np.asarray(sun_rgb, np.float64)[None], sun_dir)
        e, g, e_c, g_c, sun_seen = e + e_s, g + g_s, e_c + e_cs, g_c + g_cs, e_s > 0
    g = g / np.maximum(e, 1e-9)[:, None]
    g_c = g_c / np.maximum(e_c, 1e-9)[:, :, None]
    grad = np.c_[np.sum(g * t_vec, 1), np.sum(g * b_vec, 1)]
    grad_rgb = np.stack([np.sum(g_c * t_vec[:, None], 2), np.sum(g_c * b_vec[:, None], 2)], 2)
    return grad, grad_rgb, sun_seen


def _normal_domain(fv: FusedViews) -> np.ndarray:
    """(M,) bool: the normal-detail stage's domain over the analysis texels, the covered skin seen by at least two
    inlier views (:func:`normal_inputs`; :func:`normals_footprint` measures over the same texels)."""
    fused, s = fv.fused, fv.fused.surface
    return fused.covered[s.rows, s.cols] & (fv.skin_m > 0.5) & (fused.inlier_views[s.rows, s.cols] >= 2)


def normal_inputs(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, efit: EnvFit, env_cfg: EnvFitConfig,
                  spec: SpecularResult, cfg: BuildConfig, sun_t: np.ndarray | None = None) -> NormalInputs:
    """The normal-detail stage's rows (normal_detail.py): the domain is the covered skin seen by at least two inlier
    views; ĝ = ∇_n E / E from the fitted light (cells and sun) with the light fit's ray-tested visibility, in the
    scan format's tangent frame of each texel's triangle; no data rows near the domain's border or the sun's shadow
    edge (``normal_detail.edge_gate``). With a specular fit (and ``NormalDetailConfig.specular``), the views'
    highlights under the light the lobe was fitted with (``normal_detail.specular_rows``; the same visibility).
    ``sun_t`` (M,): the sun's transfer at the analysis texels (``LightFit.sun_transfer``); None: ray-tested here."""
    fused, mesh, s, rc = fv.fused, geo.mesh, fv.fused.surface, geo.rc
    n = cfg.analysis_px
    face, _ = rasterize_uv(mesh.uvs, mesh.faces, n)
    jac = face_uv_jacobians(mesh.vertices_m, mesh.faces, mesh.uvs)[face[s.rows, s.cols]]
    t_vec, b_vec, metric = tangent_frames(s.normals, jac)
    dom = _normal_domain(fv)
    idx = np.flatnonzero(dom)
    dirs_scan, omega = light_grid(env_cfg.height_px)
    rot = frame.world_to_scan[:3, :3]
    dirs_world = dirs_scan @ rot
    cells_rgb = _cells_without_sun(efit)
    grad = np.zeros((len(idx), 2))
    grad_rgb = np.zeros((len(idx), 3, 2))  # per channel, for the albedo's irradiance ratio
    sun_seen = np.zeros(len(idx), bool)
    hl = (highlight_setup(spec, env_cfg, rot, cfg.normal_config.highlight_roughness_scale)
          if cfg.normal_config.specular and spec.fit is not None else None)
    if hl is not None and hl["weights"].shape != fused.samples.weights.shape:
        raise ValueError(f"the specular result's sample weights {hl['weights'].shape} do not have this fusion's shape "
                         f"{fused.samples.weights.shape}: make it with estimate_specular on these views")
    if hl is not None:
        nv = len(hl["centres"])
        spec_g, spec_y, spec_w = (np.zeros((nv, len(idx), 2), np.float32), np.zeros((nv, len(idx)), np.float32),
                                  np.zeros((nv, len(idx)), np.float32))
    for start in range(0, len(idx), env_cfg.chunk_texels):
        sl = idx[start:start + env_cfg.chunk_texels]
        pts, nrm = s.points_m[sl], s.normals[sl]
        t_cells = transfer(rc, pts, nrm, dirs_world, omega, env_cfg.normal_offset_m)
        cos = nrm @ dirs_world.T
        t_sun, sun = None, None
        if efit.sun_direction is not None:
            sun_w = (np.asarray(efit.sun_direction, np.float64) @ rot)[None]
            t_sun = (transfer(rc, pts, nrm, sun_w, np.ones(1), env_cfg.normal_offset_m) if sun_t is None
                     else sun_t[sl][:, None])
            sun = (t_sun, nrm @ sun_w.T, sun_w, np.asarray(efit.sun_rgb, np.float64))
        part = slice(start, start + len(sl))
        grad[part], grad_rgb[part], sun_seen[part] = tangent_gradients(t_cells, cos, cells_rgb, dirs_world,
                                                                       t_vec[sl], b_vec[sl], sun)
        if hl is not None:
            vis = np.where(cos > 0, t_cells / np.maximum(cos, 1e-12), 0.0)
            spec_g[:, part], spec_y[:, part], spec_w[:, part] = highlight_rows(
                hl, sl, pts, nrm, vis, t_vec[sl], b_vec[sl], fused, None if t_sun is None else t_sun[:, 0])
    grad_img = np.zeros((n, n, 2))
    grad_img[s.rows[idx], s.cols[idx]] = grad
    grad_rgb_img = np.zeros((n, n, 3, 2))  # float64 like grad_dir: the ratio's channels compare with it
    grad_rgb_img[s.rows[idx], s.cols[idx]] = grad_rgb
    metric_img = np.zeros((n, n, 2, 2))
    metric_img[..., 0, 0] = metric_img[..., 1, 1] = 1.0
    metric_img[s.rows, s.cols] = metric
    domain = s.to_image(dom, fill=False)
    log_albedo = s.to_image(np.log(np.maximum(luminance(spec.albedo_m), 1e-4)))
    det = np.abs(metric[dom, 0, 0] * metric[dom, 1, 1] - metric[dom, 0, 1] * metric[dom, 1, 0])
    texel_m = float(np.median(np.sqrt(det))) / n if dom.any() else 1.0
    sun_img = np.zeros((n, n), bool)
    sun_img[s.rows[idx], s.cols[idx]] = sun_seen
    gate = edge_gate(domain, (sun_img,) if efit.sun_direction is not None else (),
                     cfg.normal_config.edge_margin_m / max(texel_m, 1e-12))
    rows = None
    if hl is not None:
        # the sun's shadow edge is the lobe model's too; the albedo edges at the domain's border are not
        gate_s = edge_gate(domain, (sun_img,) if efit.sun_direction is not None else (),
                           cfg.normal_config.edge_margin_m / max(texel_m, 1e-12), border=False)
        gate_k = gate_s[s.rows[idx], s.cols[idx]]
        rows = SpecularRows(spec_g, spec_y, (spec_w * gate_k[None]).astype(np.float32))
    return NormalInputs(log_albedo, grad_img, metric_img, domain, gate, texel_m, rows, grad_rgb_img)


def highlight_setup(spec: SpecularResult, env_cfg: EnvFitConfig, rot: np.ndarray,
                    roughness_scale: float = 1.0) -> dict[str, Any]:
    """What the highlight rows need from the specular stage, as it fitted the lobe: the light (the refined one: sky
    cells and sun, luminance, world frame), the roughness (× ``roughness_scale``, at most 1:
    ``NormalDetailConfig.highlight_roughness_scale``), k_s, the views' centres, focal lengths and the texels'
    curvature (the footprint spread; none when ``SpecularConfig.footprint`` is off) and the samples' weights without
    saturated samples (``SpecularResult``)."""
    fit = spec.fit
    if spec.centres is None or spec.weights is None:
        raise ValueError("the specular result lacks what its fit used (centres, weights): make it with "
                         "estimate_specular (a dump from before these fields must be made again)")
    sky, sun_dir, sun_rgb = sky_and_sun(fit.light, env_cfg.height_px)
    return {"sky": luminance(np.maximum(sky, 0.0)), "dirs_world": light_grid(env_cfg.height_px)[0] @ rot,
            "sun_w": None if sun_dir is None else np.asarray(sun_dir) @ rot,
            "sun_e": 0.0 if sun_rgb is None else float(luminance(np.asarray(sun_rgb))),
            "roughness": min(1.0, fit.roughness * roughness_scale), "k_s": fit.k_s, "centres": spec.centres,
            "focal": spec.focal_px,
            "curvature": spec.curvature, "weights": spec.weights}


def highlight_rows(hl: dict[str, Any], sl: np.ndarray, pts: np.ndarray, nrm: np.ndarray, vis: np.ndarray,
                   t_vec: np.ndarray, b_vec: np.ndarray, fused, t_sun: np.ndarray | None,
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The highlight rows (``normal_detail.specular_rows``) of the texels ``sl``: each view's lobe and its gradient
    (``normal_detail.lobe_and_gradient``, widened by the footprint spread as the specular fit widened it) against
    its observation; ``t_sun`` (len(sl),) the sun's transfer ``V max(0, n·ω)`` at them (``normal_inputs``'s)."""
    if hl["focal"] is None:
        spread = np.zeros((len(hl["centres"]), len(sl)))
    else:
        spread = footprint_spread(pts, nrm, hl["curvature"][sl], hl["centres"], hl["focal"])
    sun_vis = None
    if hl["sun_w"] is not None:
        cos_s = nrm @ hl["sun_w"]
        sun_vis = np.where(cos_s > 0, t_sun / np.maximum(cos_s, 1e-12), 0.0)
    wo = hl["centres"][:, None, :] - pts[None]
    wo /= np.linalg.norm(wo, axis=2, keepdims=True)
    lobe, grad = lobe_and_gradient(vis, hl["dirs_world"], hl["sky"], nrm, wo, hl["roughness"], 2.0 * spread**2,
                                   hl["sun_w"], sun_vis, hl["sun_e"])
    lobe_tb = np.stack([np.sum(grad * t_vec[None], 2), np.sum(grad * b_vec[None], 2)], 2)
    values = luminance(fused.samples.values[:, sl])
    return specular_rows(lobe, lobe_tb, values, hl["weights"][:, sl], hl["k_s"][sl].astype(np.float64))


def _normal_detail(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, efit: EnvFit, env_cfg: EnvFitConfig,
                   spec: SpecularResult, cfg: BuildConfig, sun_t: np.ndarray | None = None) -> NormalDetail:
    """Normal detail from the shading the env fit left in the albedo and from the views' highlights
    (:func:`normal_inputs`, normal_detail.py)."""
    return normal_inputs(fv, geo, frame, efit, env_cfg, spec, cfg, sun_t).estimate(cfg.normal_config)


def _resize_normals(normal_map: np.ndarray, size: int) -> np.ndarray:
    """A tangent-space normal map at ``size``² (:func:`nersemble_scan.maps.resample_signed`, renormalised)."""
    m = resample_signed(normal_map, size)
    return (m / np.maximum(np.linalg.norm(m, axis=-1, keepdims=True), 1e-8)).astype(np.float32)


@dataclass(frozen=True)
class NormalsChoice:
    """What ``BuildConfig.normals`` resolved to for one subject (:func:`resolve_normals`): ``asked`` (auto, estimate,
    flat), ``mode`` (estimate or flat: what the stages run), the measured ``footprint_m`` (the inlier views' median
    pixel footprint on the normal stage's domain, :func:`normals_footprint`) and ``texel_m`` (the analysis texel),
    the ``limit_m`` auto compares the coarser of them with, and ``reason`` (one line, for the record and the card)."""

    asked: str
    mode: str
    footprint_m: float
    texel_m: float
    limit_m: float
    reason: str

    def to_json(self) -> dict[str, Any]:
        mm = {k: (round(v * 1e3, 4) if math.isfinite(v) else None)
              for k, v in (("footprint_mm", self.footprint_m), ("texel_mm", self.texel_m),
                           ("limit_mm", self.limit_m))}  # fmt: skip
        return {"asked": self.asked, "mode": self.mode, **mm, "reason": self.reason}


def auto_normals_limit_m(normal_config: NormalDetailConfig) -> float:
    """The footprint ``--normals auto`` asks for: the upper octave of the normal stage's band resolved
    (``AUTO_NORMALS_BAND_FRACTION`` x its high-pass ``highpass_sigma_m``; 0.75 mm at the default 1.5 mm)."""
    return AUTO_NORMALS_BAND_FRACTION * float(normal_config.highpass_sigma_m)


def resolve_normals(asked: str, light_fit: str, footprint_m: float, texel_m: float,
                    normal_config: NormalDetailConfig) -> NormalsChoice:
    """``--normals`` for one subject, a pure function of the measured footprint and the config: ``estimate`` /
    ``flat`` as given; ``auto``: estimate where the light fit is env and the coarser of the views' pixel footprint
    on the skin and the analysis texel (``footprint_m``, ``texel_m``, metres) is no larger than
    :func:`auto_normals_limit_m` (the views resolve the stage's band), else flat (either NaN: not measured, flat)."""
    if asked not in NORMALS_MODES:
        raise ValueError(f"unknown normals mode {asked!r}; use one of {', '.join(NORMALS_MODES)}")
    limit = auto_normals_limit_m(normal_config)
    hp_mm = float(normal_config.highpass_sigma_m) * 1e3
    measured = (f"the inlier views' median pixel footprint on the skin {footprint_m * 1e3:.2f} mm, the analysis "
                f"texel {texel_m * 1e3:.2f} mm")
    if asked != "auto":
        return NormalsChoice(asked, asked, footprint_m, texel_m, limit, f"{asked}: --normals {asked} given ({measured})")
    if light_fit != "env":
        return NormalsChoice(asked, "flat", footprint_m, texel_m, limit,
                             f"flat (auto): the normal detail needs the env light fit (light fit {light_fit})")
    coarser = max(footprint_m, texel_m)
    if not (math.isfinite(footprint_m) and math.isfinite(texel_m)):  # max() would pass over a NaN texel
        return NormalsChoice(asked, "flat", footprint_m, texel_m, limit,
                             f"flat (auto): not measured (no covered skin seen by two views, or no texel; {measured})")
    band = f"{limit * 1e3:.2f} mm ({AUTO_NORMALS_BAND_FRACTION:g} x the normal stage's {hp_mm:g} mm high-pass)"
    if coarser <= limit:
        return NormalsChoice(asked, "estimate", footprint_m, texel_m, limit,
                             f"estimate (auto): {measured}, within {band}: the views resolve the detail band")
    return NormalsChoice(asked, "flat", footprint_m, texel_m, limit,
                         f"flat (auto): {measured}, the coarser above {band}: the views do not resolve the detail band")


_FOOTPRINT_TEXELS = 1 << 18  # the texels normals_footprint measures over at most (the median of their pairs is settled)


def normals_footprint(fv: FusedViews, geo: SubjectGeometry, cfg: BuildConfig) -> tuple[float, float]:
    """(footprint, texel) in metres: the median pixel footprint on the surface (``normal_detail.pixel_footprint_m``)
    of the analysis fusion's inlier views (the views the normal stage reads, prefiltered or not) over the stage's
    domain (:func:`_normal_domain`; without a texel there NaN, and auto gives flat, as the stage would write), at most
    ``_FOOTPRINT_TEXELS`` of them evenly strided, and the analysis texel (:func:`layout_texel_m`)."""
    fused, s = fv.fused, fv.fused.surface
    idx = np.flatnonzero(_normal_domain(fv))
    idx = idx[::max(1, -(-len(idx) // _FOOTPRINT_TEXELS))]  # strided before the weights' columns are copied
    focal = {v.serial: 0.5 * float(v.K[0, 0] + v.K[1, 1]) for v in fv.views}
    focal_px = np.array([focal[serial] for serial in fused.samples.serials])
    foot = pixel_footprint_m(s.points_m[idx], s.normals[idx], camera_centres(fv), focal_px,
                             fused.inlier_weights[:, idx], max_texels=_FOOTPRINT_TEXELS)
    return foot, layout_texel_m(geo.mesh, cfg.analysis_px)


def choose_normals(fv: FusedViews, geo: SubjectGeometry, cfg: BuildConfig) -> NormalsChoice:
    """The subject's normals mode (:func:`resolve_normals` of :func:`normals_footprint`), logged; the stages after it
    run with ``replace(cfg, normals=choice.mode)`` (``convert_subject``)."""
    foot, texel = normals_footprint(fv, geo, cfg)
    choice = resolve_normals(cfg.normals, cfg.light_fit, foot, texel, cfg.normal_config)
    log.info("normals: %s", choice.reason)
    return choice


def estimate_normal_map(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, lf: LightFit,
                        spec: SpecularResult, size: int, cfg: BuildConfig) -> NormalMap:
    """The normal-detail stage: a tangent-space normal map at ``size`` from the fused views under the fitted light.
    ``cfg.normals`` resolved (:func:`choose_normals`): ``flat``: the flat map (the shading normals are the mesh's);
    ``estimate`` (env fit): the detail the shading left in the albedo (:func:`_normal_detail`), its confidence, and
    the albedo with that shading divided out (so a relit scan does not count it twice)."""
    flat = NormalMap(geometry_normal_map(size), "geometry (flat tangent-space map; shading normals are the mesh's)")
    if cfg.normals == "flat":
        return flat
    if cfg.normals == "auto":
        raise ValueError("--normals auto is resolved per subject before the stages (choose_normals): give this stage "
                         "replace(cfg, normals=choose_normals(...).mode)")
    if lf.efit is None or lf.env_cfg is None:
        raise ValueError("--normals estimate needs the env light fit (--light-fit env)")
    s = fv.fused.surface
    detail = _normal_detail(fv, geo, frame, lf.efit, lf.env_cfg, spec, cfg, lf.sun_transfer)
    albedo_m = spec.albedo_m / detail.shading_ratio[s.rows, s.cols]  # per channel: E_c(n̂) / E_c(n0)
    note = ("estimated (tangent-space detail from the shading left in the albedo under the fitted light, "
            f"normal_detail.py; confidence in {NORMAL_CONFIDENCE_NAME}; flat outside the covered skin)")
    conf = ResizeUpsampler()(detail.confidence, size, is_mask=True)
    return NormalMap(_resize_normals(detail.normal_map, size), note, conf, albedo_m.astype(np.float32),
                     detail.to_json())


def assemble_maps(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, lf: LightFit, spec: SpecularResult,
                  cfg: BuildConfig) -> ReleaseMaps:
    """The quality record and the maps at the output size (diffuse unclipped above, specular, normal, skin). Raises
    ValueError when the texture is larger than the analysis size and :func:`fuse_fine` has not run (``fv.fine``
    None, ``fv.source_views`` set)."""
    if fv.source_views is not None:  # fuse_fine not run: the analysis texture upsampled would pass as the texture
        raise ValueError(f"the texture ({cfg.texture_size_px}²) is larger than the analysis fusion "
                         f"({fv.fused.surface.size_px}²) but was not fused at its own size: run fuse_fine before "
                         "assemble_maps")  # fmt: skip
    fused, s, skin_m = fv.fused, fv.fused.surface, fv.skin_m
    covered_m = fused.covered[s.rows, s.cols]
    skin_cov = covered_m & (skin_m > 0.5)
    irr = lf.irradiance
    size = int(cfg.output_size_px or cfg.texture_size_px)
    normal = estimate_normal_map(fv, geo, frame, lf, spec, size, cfg)
    albedo_m = spec.albedo_m if normal.albedo_m is None else normal.albedo_m
    quality = quality_record(lf.residual, albedo_m[skin_cov], None if irr is None else irr[skin_cov],
                             len(fused.views_used()), cfg.min_views, cfg.env.shadow_fraction)
    up = ResizeUpsampler()
    if fv.fine is None:
        albedo = s.to_image(np.maximum(albedo_m, 0.0).astype(np.float32))  # unclipped above (EXR); no negative
        albedo = dilate_fill(albedo, fused.covered).astype(np.float32)
        skin_full = np.clip(dilate_fill(fv.skin_uv, fused.geometry), 0.0, 1.0)
    else:  # the texture fused at its own size, divided by the irradiance at its texels
        sf = fv.fine.surface
        albedo = sf.to_image(np.maximum(fine_albedo(fv, geo, frame, lf, albedo_m, cfg), 0.0).astype(np.float32))
        albedo = dilate_fill(albedo, fv.fine.covered).astype(np.float32)
        skin_full = np.clip(dilate_fill(fv.fine_skin_uv, fv.fine.geometry), 0.0, 1.0)
    diffuse = np.maximum(up(albedo, size), 0.0).astype(np.float32)
    material, spec_map = MaterialParams(), default_specular(size)
    if spec.fit is not None:
        material = replace(material, specular_roughness=spec.fit.roughness)
        k_img = dilate_fill(s.to_image(spec.fit.k_s / np.float32(material.specular_f0)), fused.covered)
        spec_map = np.repeat(np.maximum(up(k_img, size), 0.0)[..., None], 3, axis=2).astype(np.float32)
    return ReleaseMaps(size, up, diffuse, spec_map, normal, up(skin_full, size, is_mask=True), material, quality)


def fine_albedo(fv: FusedViews, geo: SubjectGeometry, frame: ScanFrame, lf: LightFit, albedo_m: np.ndarray,
                cfg: BuildConfig) -> np.ndarray:
    """(M_fine, 3) the diffuse albedo of the texels of ``fv.fine`` (the texture fused from the views at its own
    size). The fine fusion's own albedo is ``ρ = π F / E`` — what the light fit solves per texel (``ρ = π Σ w I E /
    Σ w E²`` with E the same for every view of a texel is π times the inlier mean over E) — with F the fine fusion
    and E the fitted light's irradiance at the fine texels: the sky's part (smooth: 16 x 32 cells) resampled
    bilinearly from the analysis size, the point sun's part ray-tested at every fine texel (its shadow edges are
    sharp); ``--light-fit none``: F / white level. With ``BuildConfig.fine_low_band`` (default) and an analysis
    fusion that read the views prefiltered (``fv.analysis_prefiltered``: box-downsampled by a factor above 1) only
    its high band is kept: ``maps.combine_bands`` (a ratio field bounded to [1/2, 2]) of the analysis-size albedo
    ``albedo_m`` (the final one, after the later
    stages' corrections: specular, normal detail) with it, so the map's low band is the analysis fusion's (its
    prefiltered views average about 9 pixels per texel; the fine texel reads 2 x 2 by bilinear sampling) and the
    detail above the analysis size's Nyquist frequency is the fine fusion's, whole; where the analysis fusion
    covers no texel the fine map keeps its own low band. Without a prefilter the analysis fusion reads the same
    pixels as the fine one, coarser (no less noise: at 192 px its low band was the worse, docs/nersemble_scan.md).
    Otherwise: ``ρ`` with the later stages' corrections carried
    over as a ratio resampled from the analysis size."""
    fine, fused, s = fv.fine, fv.fused, fv.fused.surface
    sf, n_f = fine.surface, fine.size_px
    f_fine = fine.texture[sf.rows, sf.cols].astype(np.float64)
    if lf.irradiance is None:
        rho = f_fine / cfg.white_level
    else:
        sky = np.asarray(lf.irradiance, np.float64)
        sun = lf.efit is not None and lf.efit.sun_direction is not None
        if sun:
            sun_w = np.asarray(lf.efit.sun_direction, np.float64) @ frame.world_to_scan[:3, :3]
            sun_rgb = np.asarray(lf.efit.sun_rgb, np.float64)
            t_c = lf.sun_transfer
            if t_c is None:  # a LightFit made without it
                t_c = sun_transfer(geo.rc, s.points_m, s.normals, lf.efit, frame.world_to_scan[:3, :3],
                                   lf.env_cfg.normal_offset_m)
            sky = sky - t_c[:, None] * sun_rgb[None]
        sky_img = dilate_fill(s.to_image(np.maximum(sky, 0.0).astype(np.float32)), fused.geometry)
        e = resample_signed(sky_img, n_f)[sf.rows, sf.cols].astype(np.float64)
        if sun:
            chunk = 1 << 18
            for start in range(0, len(sf.rows), chunk):
                sl = slice(start, start + chunk)
                t_f = transfer(geo.rc, sf.points_m[sl], sf.normals[sl], sun_w[None], np.ones(1),
                               lf.env_cfg.normal_offset_m)[:, 0]
                e[sl] += t_f[:, None] * sun_rgb[None]
        covered = fused.covered[s.rows, s.cols]
        floor = 0.02 * np.mean(lf.irradiance[covered], axis=0, keepdims=True) if covered.any() else 1e-6
        rho = math.pi * f_fine / np.maximum(e, floor)
    if cfg.fine_low_band and fv.analysis_prefiltered:
        rho_img = dilate_fill(sf.to_image(np.maximum(rho, 0.0).astype(np.float32)), fine.covered)
        del rho
        own_low = ResizeUpsampler()(rho_img, s.size_px)  # the fine map's own low band where no analysis texel
        low = np.where(fused.covered[..., None], s.to_image(np.maximum(albedo_m, 0.0).astype(np.float32)), own_low)
        return combine_bands(low, rho_img)[sf.rows, sf.cols]
    if albedo_m is not lf.albedo_m:  # a later stage changed the analysis-size albedo: carry its ratio over
        ratio = np.where(lf.albedo_m > 1e-6, albedo_m / np.maximum(lf.albedo_m, 1e-6), 1.0)
        ratio_img = dilate_fill(s.to_image(ratio.astype(np.float32)), fused.covered)
        rho = rho * resample_signed(ratio_img, n_f)[sf.rows, sf.cols]
    return rho


def config_record(cfg: BuildConfig) -> dict[str, Any]:
    """The build options a scan's record keeps (``nersemble_scan.json``'s ``config``), as JSON reads them back: what a
    resumed build compares with each published subject's (:func:`check_resume`) and packaging compares across the
    subjects (:func:`package_release`)."""
    fcfg = replace(cfg.fusion, texture_size_px=cfg.texture_size_px)
    record = {"fusion": asdict(fcfg), "env": asdict(cfg.env), "white_level": cfg.white_level,
              "clean": cfg.clean, "min_views": cfg.min_views, "normals": cfg.normals,
              "light_jobs": asdict(cfg.light_jobs), "fine_low_band": cfg.fine_low_band,
              "light_fit": cfg.light_fit, "texture_format": cfg.texture_format,
              "output_size_px": cfg.output_size_px, "analysis_size_px": cfg.analysis_size_px,
              "analysis_prefilter": cfg.analysis_prefilter, "delighter": cfg.delighter,
              "delighter_path": cfg.delighter_path, "landmark_detector": cfg.landmark_detector,
              **({"normal_detail": asdict(cfg.normal_config)} if cfg.normals != "flat" else {}),
              **({"specular": asdict(cfg.specular_config)} if cfg.specular == "estimate" else {})}
    return _options_that_apply(json.loads(json.dumps(record)))


def _options_that_apply(config: dict[str, Any]) -> dict[str, Any]:
    """A recorded ``config`` without the options of stages its own options say did not run, so an option a build
    ignores is not compared on a resume (review19, tidy20): the light jobs and the specular stage's options only
    with the env fit (``estimate_specular`` writes the default map without one), the normal stage's options only with
    the env fit too and ``normals`` ``auto`` read as the ``flat`` it gives there (a release of the older default
    ``flat`` under ``--light-fit sh`` is the same build), the specular job's light only with the specular stage (its
    ``specular`` options recorded), ``auto_share`` only with the auto albedo light. Applied
    to this build's record and to a published one's (:func:`recorded_config`), which may hold them: written before
    they were dropped (light20 recorded every light job with any light fit; until tidy20 the specular options with
    any light fit and ``auto_share`` with any albedo light)."""
    out = dict(config)
    fit = out.get("light_fit")  # an older record's from its top-level fields (recorded_config); unknown: kept
    if fit is not None and fit != "env":
        out.pop("light_jobs", None)
        out.pop("specular", None)
        out.pop("normal_detail", None)
        if out.get("normals") == "auto":  # without the env fit auto always gives flat (resolve_normals)
            out["normals"] = "flat"
    jobs = out.get("light_jobs")
    if isinstance(jobs, dict):
        out["light_jobs"] = {k: v for k, v in jobs.items() if not (
            (k == "specular" and "specular" not in out) or (k == "auto_share" and jobs.get("albedo") != "auto"))}
    return out


# options an older record's config lacks but its top-level fields hold in effect (review17): compared as the
# effective value, (the record's, this build's); the others an older record lacks read "not recorded"
_RECORD_FIELDS: dict[str, tuple[Any, Any]] = {
    "light_fit": (lambda r: r["light"]["model"], lambda c: c.light_fit),
    "delighter": (lambda r: r["delighter"], lambda c: c.delighter),
    "output_size_px": (lambda r: r["map_size_px"], lambda c: int(c.output_size_px or c.texture_size_px)),
    "analysis_size_px": (lambda r: r["analysis_size_px"], lambda c: c.analysis_px),
    "texture_format": (lambda r: "exr" if "diffuse_albedo.exr" in r["files"] else "png" if "diffuse_albedo.png"
                       in r["files"] else None, lambda c: c.texture_format),
}


def recorded_config(record: dict[str, Any], cfg: BuildConfig | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the record's options, this build's ``config_record``, or {} without ``cfg``): an option of
    ``_RECORD_FIELDS`` the record's ``config`` lacks is taken, on both sides, as the effective value its top-level
    fields hold (an older version's record); the options of stages the record's own options say did not run are
    dropped from it (:func:`_options_that_apply`: an earlier version recorded some of them)."""
    rec = record.get("config")
    rec = dict(rec) if isinstance(rec, dict) else {}
    cur = config_record(cfg) if cfg is not None else {}
    for key, (from_record, from_cfg) in _RECORD_FIELDS.items():
        if key in rec:
            continue
        try:
            value = from_record(record)
        except (KeyError, TypeError):
            continue
        if value is not None:
            rec[key] = value
            if cfg is not None:
                cur[key] = from_cfg(cfg)
    return _options_that_apply(rec), cur


class ResumeMismatch(ValueError):
    """A resumed build met published subjects built under other options (their records' ``config``)."""


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _same_value(a: Any, b: Any) -> bool:
    """``a == b``, or both NaN, recursively through lists/tuples and dicts (the JSON a record reads back)."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_value(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_value(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def config_differences(recorded: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """The options (dotted, e.g. ``specular.refine_spread_region``) whose recorded value differs from this build's,
    each as ``option 'recorded' (this build: 'current')``; an option one side lacks reads "not recorded" / "not set"
    (a record of an older version that had no such option, or a stage this build does not run). Values compare
    equal as Python compares them (``1`` == ``1.0`` == ``True``: a release built through the API with an int,
    resumed through the CLI's float) or both NaN, lists and dicts element by element (:func:`_same_value`). The
    top-level options come first (a refusal names its first three), and where ``normals`` differs the
    ``normal_detail.*`` options are left out (the stage ran on one side only: its options follow from the mode)."""
    a, b = _flat(recorded), _flat(current)
    normals_differ = not _same_value(a.get("normals"), b.get("normals"))
    out = []
    for k in sorted(set(a) | set(b), key=lambda k: (k.count(".") > 0, k)):
        if k in a and k in b and _same_value(a[k], b[k]):
            continue
        if normals_differ and k.startswith("normal_detail."):
            continue
        was = repr(a[k]) if k in a else "not recorded"
        now = repr(b[k]) if k in b else "not set"
        out.append(f"{k} {was} (this build: {now})")
    return out


def check_resume(rel: Path, scan_ids: list[str], cfg: BuildConfig,
                 frames: dict[str, tuple[str, int]] | None = None) -> None:
    """Refuse to resume over published subjects built under other options (issue 20's ksmap20: a release resumed
    across versions mixed ``specular.refine_spread_region`` "skin" and "covered" subjects, each skipped as done).
    Raises :class:`ResumeMismatch` (one line: each such subject and its first differing options) before anything is
    converted; a subject whose record cannot be read is named too (the build would skip it as done). Options are
    the record's ``config`` (:func:`config_record`; an older record's missing options from its top-level fields
    where they hold them, :func:`recorded_config`): an option a newer version adds reads "not recorded" in an older
    subject's record and refuses the resume, as its default may not be what the older code did. ``frames``
    (scan id → the selection's sequence and frame): a subject published from another sequence or frame is refused
    too (the selection changed since)."""
    lines = []
    for sid in scan_ids:
        f = rel / sid / RECORD_NAME
        if not f.is_file():
            continue
        try:
            record = json.loads(f.read_text(encoding="utf-8"))
            recorded, current = recorded_config(record, cfg)
        except (OSError, UnicodeDecodeError, ValueError, AttributeError) as exc:
            lines.append(f"{sid}'s record {RECORD_NAME} is unreadable ({exc})")  # skipped as done otherwise
            continue
        diffs = config_differences(recorded, current)
        was = (record.get("sequence"), record.get("frame"))
        if frames is not None and sid in frames and None not in was:  # (every record this toolkit writes holds them)
            seq, frame = frames[sid]
            if was != (seq, int(frame)):
                diffs.insert(0, f"sequence/frame {was[0]!r} {was[1]!r} (this selection: {seq!r} {int(frame)})")
        if diffs:
            more = f" and {len(diffs) - 3} more option(s)" if len(diffs) > 3 else ""
            lines.append(f"{sid} was built with {'; '.join(diffs[:3])}{more}")
    if lines:
        raise ResumeMismatch(
            f"{rel}: {'; '.join(lines)} — resume with the options those subjects were built with, build into a new "
            f"--out, or delete their folders to rebuild them")


def write_subject(out: Path, sel: Selection, cfg: BuildConfig, cap: Capture, geo: SubjectGeometry, lms: Landmarks,
                  frame: ScanFrame, fv: FusedViews, lf: LightFit, spec: SpecularResult,
                  maps: ReleaseMaps, normals_choice: NormalsChoice | None = None) -> dict[str, Any]:
    """Write the scan (renderers.scan.write_scan), the previews, the light, the confidence and coverage maps and,
    last, ``nersemble_scan.json``; returns the record (``normals_choice``: the subject's :func:`choose_normals`,
    recorded as ``normals``; ``cfg`` the build's options as asked, ``--normals auto`` included)."""
    mesh, fused, to_scan, s = geo.mesh, fv.fused, frame.world_to_scan, fv.fused.surface
    n, size, up, lm3d = cfg.texture_size_px, maps.size, maps.upsampler, lms.points_m
    tex = fv.fine if fv.fine is not None else fused  # the texture at its own size: coverage and layout
    vertices = mesh.vertices_m @ to_scan[:3, :3].T + to_scan[:3, 3]
    normals = mesh.normals @ to_scan[:3, :3].T
    sid = scan_id_for(sel.pid)
    light = dict(lf.light)
    scan = Scan(
        scan_id=sid, root=out, vertices_m=vertices, faces=mesh.faces, uvs=mesh.uvs, vertex_normals=normals,
        diffuse_albedo=maps.diffuse, specular_albedo=maps.specular, normal_map=maps.normal.image,
        skin_mask=maps.skin, landmarks68_m=None if lm3d is None else lm3d @ to_scan[:3, :3].T
        + to_scan[:3, 3], landmarks68_vertex_ids=lms.ids, landmarks68_surface=lms.surface,  # barycentric: any frame
        material=maps.material, licence=cfg.licence,
        source=(f"NeRSemble participant {sel.pid:03d}, {sel.sequence} frame {sel.frame}; diffuse estimated (fusion of "
                f"{len(fused.views_used())} views, delighter {fv.delighter}, light fit {cfg.light_fit}); "
                f"specular {'estimated' if spec.fit is not None else 'default'}; normal "
                f"{'from geometry' if maps.normal.confidence is None else 'estimated (shading, fitted light)'}; see "
                "nersemble_scan.json"),
        source_vertex_ids=mesh.source_vertex_ids,
    )
    write_scan(scan, out, texture_format=cfg.texture_format)
    if cfg.texture_format == "exr":
        write_png(out / PREVIEW_NAME, np.clip(maps.diffuse, 0.0, 1.0), srgb=True)
    if lf.light_map is not None:
        write_exr(out / LIGHT_NAME, lf.light_map)
    if spec.fit is not None:
        light["specular"] = spec.fit.to_json()
        write_png(out / SPECULAR_CONFIDENCE_NAME, up(dilate_fill(s.to_image(spec.fit.confidence), fused.covered),
                                                    size, is_mask=True), srgb=False, bits=8)
    if maps.normal.confidence is not None:
        light["normal_detail"] = maps.normal.record
        write_png(out / NORMAL_CONFIDENCE_NAME, maps.normal.confidence, srgb=False, bits=8)
    n_views = max(len(fv.views), 1)
    write_png(out / COVERAGE_NAME, up(np.clip(tex.inlier_views / n_views, 0, 1), size, is_mask=True), srgb=False,
              bits=8)
    layout = tex.geometry
    skin_layout = layout & ((fv.skin_uv if fv.fine is None else fv.fine_skin_uv) > 0.5)
    record = {
        "scan_id": sid, "subject": int(sel.pid), "sequence": sel.sequence, "frame": int(sel.frame),
        "selection_reason": sel.reason, "frame_reason": sel.frame_reason,
        "views_used": fused.views_used(), "views_total": len(cap.all_cams),
        "views_missing": dict(sorted(cap.missing.items())),
        "coverage_layout": float(tex.covered[layout].mean()) if layout.any() else 0.0,
        "coverage_skin": float(tex.covered[skin_layout].mean()) if skin_layout.any() else 0.0,
        "light": light, "quality": maps.quality, "delighter": fv.delighter,
        "upsampler": up.name if size != n else "none", "texture_size_px": n, "map_size_px": size,
        "analysis_size_px": cfg.analysis_px,
        "maps": {"diffuse_albedo": {"env": "estimated (multi-view fusion, per-view delighting, visibility-aware "
                                           "environment light fit)",
                                    "sh": "estimated (multi-view fusion, per-view delighting, global SH light fit)",
                                    "none": "estimated (multi-view fusion, per-view delighting)"}[cfg.light_fit]
                 + ("; unclipped EXR, clipped sRGB preview in " + PREVIEW_NAME if cfg.texture_format == "exr" else
                    "; clipped to [0, 1] (PNG)"),
                 "specular_albedo": ("estimated (GGX lobe fitted to the views' view-dependent signal under the fitted "
                                     f"light, roughness {spec.fit.roughness:.2f}; confidence in "
                                     f"{SPECULAR_CONFIDENCE_NAME})" if spec.fit is not None else
                                     "default (1.0 x material.specular_f0 = 0.028)"),
                 "normal": maps.normal.note,
                 "skin_mask": "fused from per-view landmark skin masks (datagen.face_masks)" if lm3d is not None
                 else "all ones (no landmarks)",
                 "upsampling": f"{up.name} (plain resampler) {n} -> {size}" if size != n else "none",
                 "analysis": (f"diffuse albedo fused from the views at {n}²"
                              + (f", its low band (below the Nyquist frequency of {cfg.analysis_px}²) from the "
                                 f"{cfg.analysis_px}² albedo" if cfg.fine_low_band and fv.analysis_prefiltered
                                 else "")
                              + f"; the light, the specular map and the normal detail estimated on a "
                              f"{cfg.analysis_px}² fusion, their maps resized to {size}²"
                              if cfg.analysis_px < n else f"every map estimated at {n}²")},
        "geometry": {"file": geo.path.name, "notes": list(mesh.notes), "world_to_scan": to_scan.tolist(),
                     "scan_frame": frame.note, "landmarks": lms.note},
        "config": config_record(cfg),
    }
    if normals_choice is not None:
        record["normals"] = normals_choice.to_json()
    record["files"] = {p.name: sha256_file(p) for p in sorted(out.iterdir()) if p.is_file() and p.name != RECORD_NAME}
    atomic_write(out / RECORD_NAME, json.dumps(record, indent=1, sort_keys=True) + "\n")
    return record


def convert_subject(root: Path, geometry_dir: Path, sel: Selection, cfg: BuildConfig, out: Path) -> dict[str, Any]:
    """Convert one selected subject into the scan folder ``out`` (written in place); returns its record."""
    if cfg.specular not in ("estimate", "none"):
        raise ValueError(f"unknown specular mode {cfg.specular!r}; use estimate or none")
    cap = open_capture(root, sel, cfg.min_views)
    geo = load_geometry(geometry_dir, sel.pid, cfg.clean)
    lms = find_landmarks(geo, cap, sel.pid, cfg.landmark_detector)
    frame = scan_frame(geo, lms, cap.cams)
    fv = fuse_views(cap, geo, lms, sel, cfg)
    choice = choose_normals(fv, geo, cfg)
    run = replace(cfg, normals=choice.mode)  # the stages see estimate or flat; the record keeps what was asked
    lf = fit_light(fv, geo, frame, run)
    spec = estimate_specular(fv, geo, frame, lf, run)
    lf, spec = settle_albedo_light(fv, geo, frame, lf, spec, run)
    fv = fuse_fine(fv, geo, lms, run)
    maps = assemble_maps(fv, geo, frame, lf, spec, run)
    return write_subject(out, sel, cfg, cap, geo, lms, frame, fv, lf, spec, maps, choice)


def lift_landmarks(rc: Raycaster, mesh, K: np.ndarray, world_to_camera: np.ndarray, lm2d: np.ndarray,
                   ) -> SurfacePoints | None:
    """68 points on the mesh's triangles (face ids into ``mesh.faces``) under 2D landmarks (continuous pixels): the
    ray through each landmark meets the plane of the triangle it hits, and that point is put on the surface (the
    mesh's closest point, ``renderers.mesh.closest_surface_points``: the point itself when the triangle holds it);
    a ray that misses (a contour point just outside the silhouette) takes the vertex closest to the ray. None when
    more than 10 rays miss (the landmarks do not fit the mesh)."""
    centre = camera_centre(world_to_camera)
    lm = np.asarray(lm2d, np.float64)
    best_t, best_prim, dirs = np.full(len(lm), np.inf), np.full(len(lm), -1), None
    # five rays per landmark (centre and +-0.3 px): a ray through a vertex or edge can slip between triangles
    for dx, dy in ((0.0, 0.0), (0.3, 0.0), (-0.3, 0.0), (0.0, 0.3), (0.0, -0.3)):
        origins, d = pixel_rays(K, world_to_camera, lm + [dx, dy])
        if dirs is None:
            dirs = d
        _, t_i, prim_i = rc.first_hit(origins, d)
        closer = t_i < best_t
        best_t[closer], best_prim[closer] = t_i[closer], prim_i[closer]
    hit, t, prim = np.isfinite(best_t), best_t, best_prim
    if (~hit).sum() > 10:
        return None
    points = np.empty((len(dirs), 3))
    if hit.any():  # the landmark's own ray (not a jittered one) on the plane of the nearest hit's triangle
        tri = mesh.vertices_m[mesh.faces[prim[hit]]]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        along = np.sum(normal * dirs[hit], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_plane = np.sum(normal * (tri[:, 0] - centre), axis=1) / along
        near = np.isfinite(t_plane) & (np.abs(t_plane - t[hit]) <= 0.01 * t[hit])  # else grazing: the hit distance
        points[hit] = centre + dirs[hit] * np.where(near, t_plane, t[hit])[:, None]
    for i in np.flatnonzero(~hit):
        rel = mesh.vertices_m - centre
        along = rel @ dirs[i]
        perp = np.linalg.norm(rel - along[:, None] * dirs[i], axis=1)
        points[i] = mesh.vertices_m[int(np.argmin(np.where(along > 0, perp, np.inf)))]
    face_ids, weights, _ = closest_surface_points(mesh.vertices_m, mesh.faces, points)
    return SurfacePoints(face_ids, weights)


def _produce(root: str, geometry_dir: str, sel_json: dict, cfg: BuildConfig, release: str) -> Status:
    sel = Selection(**sel_json)
    rel = Path(release)
    sid = scan_id_for(sel.pid)
    return publish_staged(rel, sid, rel / sid, RECORD_NAME,
                          lambda stage: convert_subject(Path(root), Path(geometry_dir), sel, cfg, stage), key_field="scan_id")


def build_release(nersemble: str | Path, geometry: str | Path, release: str | Path, cfg: BuildConfig | None = None,
                  selection: SelectionConfig | None = None, *, workers: int = 1, executor: str = "local",
                  shard_index: int = 0, shard_count: int = 1, package: bool | None = None,
                  progress: bool = True, detector=None, ray_address: str | None = None) -> JobResult:
    """Select, convert (resumable, sharded), and — unsharded, or when ``package`` — package the release.

    ``detector``: landmark function for the neutral-frame criterion (e.g. ``select.LazyLandmarks()``), or None.
    """
    cfg = cfg or BuildConfig()
    scfg = selection or SelectionConfig()
    rel = Path(release)
    rel.mkdir(parents=True, exist_ok=True)
    rows = select_subjects(nersemble, scfg, detector)
    job = JobConfig(workers=workers, executor=executor, ray_address=ray_address, shard_index=shard_index,
                    shard_count=shard_count, max_failures=None, progress=progress)  # a failing subject never stops the build
    chosen = job.mine([x for x in rows if x.selected])
    # before anything is written, converted or skipped: a refused rerun leaves the release as it was (review17: the
    # selection was written first, so a refused rerun had replaced selection.parquet)
    check_resume(rel, [scan_id_for(r.pid) for r in chosen], cfg, {scan_id_for(r.pid): (r.sequence, r.frame)
                                                                   for r in chosen})
    write_selection(rel / SELECTION_NAME, rows, scfg)
    if not any(r.selected or r.failed for r in rows):
        why = "; ".join(f"{r.pid:03d}: {r.reason}" for r in rows) or "no participant folders with camera_params.json"
        raise reader.NersembleError(f"{nersemble}: no subject to convert ({why})")
    jobs = [(scan_id_for(r.pid), (str(nersemble), str(geometry), asdict(r), cfg, str(rel))) for r in chosen]
    result = run_jobs(_produce, jobs, rel, job, done=lambda sid: (rel / sid / RECORD_NAME).is_file(),
                      desc="subjects", unit="scan")
    for r in job.mine([x for x in rows if x.failed]):  # damaged downloads: failures, named, not silent skips
        sid = scan_id_for(r.pid)
        atomic_write(failure_path(rel, sid), json.dumps({"scan_id": sid, "error": r.reason, "traceback": ""}, indent=2))
        log.warning("scan %s failed: %s", sid, r.reason)
        result.planned += 1
        result.failed.append(sid)
    if (package if package is not None else shard_count == 1) and _scan_dirs(rel):
        package_release(rel, nersemble)
    return result


# --------------------------------------------------------------------------- packaging


def _scan_dirs(rel: Path) -> list[Path]:
    return sorted(d for d in rel.iterdir() if d.is_dir() and (d / RECORD_NAME).is_file())


def _normals_lines(records: list[dict]) -> list[str]:
    """The card's line on the normal maps' modes (the records' ``normals``, :func:`resolve_normals`): the scans per
    decision with the range of the views' footprint on the skin and the rule of ``--normals auto`` (the card names
    no scan that converted; each scan's own decision and reason are in its record). None without such records."""
    chosen = [r["normals"] for r in records if isinstance(r.get("normals"), dict) and "mode" in r["normals"]]
    if not chosen:
        return []
    groups: dict[str, list[dict]] = {}
    for c in chosen:
        why = str(c.get("reason", c["mode"])).split(":")[0]  # "estimate (auto)", "flat (auto)", "flat" (given), ...
        if c.get("asked") == "auto" and "env light fit" in str(c.get("reason", "")):
            why += " without the env light fit"
        groups.setdefault(why if c.get("asked") == "auto" else f"{why} (given)", []).append(c)
    parts = []
    for why, cs in sorted(groups.items()):
        feet = [float(c["footprint_mm"]) for c in cs if isinstance(c.get("footprint_mm"), (int, float))]
        span = f", the views' footprint on the skin {min(feet):.2f}–{max(feet):.2f} mm" if feet else ""
        parts.append(f"{why} in {len(cs)} scan(s){span}")
    limit = chosen[0].get("limit_mm")
    rule = (f" `--normals auto` (the default) estimates the detail where the light fit is env and both the inlier "
            f"views' median pixel footprint on the skin and the analysis texel are at most {limit} mm (half the normal "
            "stage's high-pass: the views resolve its band), else writes the flat map;"
            if any(c.get("asked") == "auto" for c in chosen) else "")  # no scan asked auto: its rule applies to none
    return [f"- **Normal map mode**: {'; '.join(parts)}.{rule} Each scan's decision, footprint and reason: `normals` "
            "in its nersemble_scan.json."]


def _estimated(record: dict, key: str) -> bool:
    return str(record.get("maps", {}).get(key, "")).startswith("estimated")


def _specular_line(records: list[dict]) -> str:
    """The card's specular line from the records' ``maps.specular_albedo``: estimated in how many scans, the
    documented default (``MaterialParams``) in the others."""
    m, n = MaterialParams(), sum(_estimated(r, "specular_albedo") for r in records)
    default = f"the documented default 1.0 × F0 {m.specular_f0:g}, roughness {m.specular_roughness:g}, not measured"
    if n == 0:
        return f"- **Specular albedo**: {default}."
    est = (f"estimated in {n} of {len(records)} scans (a GGX lobe fitted to the views' view-dependent signal under "
           f"the fitted light, its roughness and `{SPECULAR_CONFIDENCE_NAME}` per scan)")
    return f"- **Specular albedo**: {est}" + (f"; in the others {default}." if n < len(records) else ".")


def _card(records: list[dict], meta_rows: dict[int, dict[str, str]], excluded: list[dict],
          demographics: list[str], unconverted: dict[str, str] | None = None) -> str:
    flagged = [r for r in records if r.get("quality", {}).get("flagged")]
    lines = [
        "# NeRSemble-Scan release", "",
        "Relightable head scans converted from multi-view NeRSemble captures by `nersemble-scan build` "
        "(opendelight-datagen). Each folder is a scan in the toolkit's format (docs/scan_format.md): "
        "`datagen pairs scans --scans RELEASE` reads it unchanged.", "",
        "## What is estimated and how", "",
        "- **Diffuse albedo**: estimated. Per view the frame is delighted by a plug-in (recorded per scan), fused into "
        "UV (visibility by ray casting, weights from view angle, silhouette distance and skin mask, weighted-median "
        "outlier rejection, seam dilation), then a global light is fitted jointly with the albedo (recorded per scan: "
        "`env` = a coarse equirect environment with cast shadows by ray tests, non-negative least squares with a "
        "smoothness prior; `sh` = order-2 spherical harmonics without visibility), constant-albedo prior, no learned "
        "prior; interreflection is ignored. The albedo is stored unclipped (`diffuse_albedo.exr`, linear); "
        f"`{PREVIEW_NAME}` is a clipped sRGB preview. Per-scan fit residuals are in `manifest.parquet`.",
        _specular_line(records),
        ("- **Normal map**: estimated in the scans whose `maps.normal` says so (tangent-space detail from the shading "
         "left in the albedo under the fitted light"
         + (" and, where the specular map is estimated, the views' highlights"
            if any(_estimated(r, "normal") and _estimated(r, "specular_albedo") for r in records) else "")
         + f", `{NORMAL_CONFIDENCE_NAME}` per scan, flat off the covered skin); otherwise flat, the shading normals "
         "coming from the input geometry."
         if any(_estimated(r, "normal") for r in records) else
         "- **Normal map**: flat; shading normals come from the input geometry, which is the user's reconstruction."),
        *_normals_lines(records),
        "- **Upsampling**: a plain resampler when the map size exceeds the fused texture (no detail is invented).",
        "- **Coverage**: `coverage.png` per scan (fraction of views whose sample was used per texel).", "",
        "## Quality", "",
        "Per scan (`manifest.parquet`): `data_residual_rel`, `skin_at_bounds_frac` (skin albedo at or beyond 0 or 1), "
        "`skin_shadow_frac` (skin seen only in shadow), `n_views`. Limits: "
        + ", ".join(f"{k} ≤ {v}" for k, v in QUALITY_LIMITS.items()) + "; views used ≥ the build's min views. "
        f"Flagged scans (`quality_flagged`): {len(flagged)}.",
    ]
    lines += [f"- {r['scan_id']}: " + "; ".join(r["quality"]["reasons"]) for r in flagged]
    lines += [
        "", "## Selection", "",
        "Subjects with glasses or other accessories in `metadata_sequences.csv` are excluded, plus explicit "
        "include/exclude lists; the sequence comes from the metadata's availability marks (never BACKGROUND or "
        "GLASSES); cameras without images (partial downloads) are left out and listed per scan (`views_missing`); "
        "one neutral frame per subject (mouth closed, eyes at their usual opening, from landmarks; or given). The "
        "full table with reasons is `selection.parquet`.", "",
        "## Counts", "",
        f"- scans: {len(records)}",
        f"- subjects not converted: {len(excluded)}",
    ]
    damaged = [r for r in excluded if r.get("failed")]
    if damaged:  # files there but unreadable: a failure to fix (re-download), not a choice
        lines.append(f"- of them **failed** (files present but unreadable; re-download, then rerun the build): {len(damaged)}")
        lines += [f"  - {int(r['pid']):03d}: {r['reason']}" for r in damaged]
    if unconverted:  # selected, but the conversion failed (failures/<scan_id>.json): also to fix, then rebuild
        lines.append(f"- selected but **failed** to convert (the message is in `{FAILURES_DIR}/<scan_id>.json`; fix, "
                     f"then rerun the build): {len(unconverted)}")
        lines += [f"  - {sid}: {_error_type(why)}" for sid, why in unconverted.items()]
    for col in demographics:
        vals = [meta_rows.get(r["subject"], {}).get(col) for r in records]
        vals = [v for v in vals if v]
        if vals:
            counts = {v: vals.count(v) for v in sorted(set(vals))}
            lines.append(f"- {col}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    lines += ["", "## Licence", "",
              f"Derived from NeRSemble. {SOURCE_LICENCE}. Obtain access to NeRSemble and accept its terms before "
              "using or sharing this release; the toolkit's own code is Apache-2.0.", "",
              "## Files", "", "`manifest.parquet` (one row per scan, sha256 of every file), `checksums.sha256` "
              "(`sha256sum -c checksums.sha256`), `selection.parquet`. Check with `nersemble-scan verify RELEASE`.", ""]
    return "\n".join(lines)


def _error_type(why: str) -> str:
    """The exception type of a failure record's ``error`` ("Type: message", as ``publish_staged`` writes it), for
    the card: the message can hold per-run paths (``.staging/<scan_id>.<pid>``) and the card's bytes must not
    depend on the run; "failed" when the record gives no type."""
    head = why.split(":", 1)[0].strip()
    return head if ":" in why and re.fullmatch(r"[A-Za-z_][\w.]*", head) else "failed"


def _subject_metadata(nersemble: str | Path | None) -> tuple[dict[int, dict[str, str]], list[str]]:
    """{pid: demographics} from ``metadata_participants.csv`` (every column, lower-cased names) over
    ``metadata_sequences.csv``'s demographic columns, and the demographic column names."""
    if nersemble is None:
        return {}, list(DEMOGRAPHIC_COLUMNS)
    seq_meta, people = reader.read_metadata(nersemble), reader.read_participants(nersemble)
    out: dict[int, dict[str, str]] = {}
    for pid in sorted(set(seq_meta) | set(people)):
        row = {k.lower(): v for k, v in seq_meta.get(pid, {}).items() if k.lower() in DEMOGRAPHIC_COLUMNS}
        row.update({k.lower(): v for k, v in people.get(pid, {}).items()})
        out[pid] = row
    extra = sorted({k for r in out.values() for k in r} - set(DEMOGRAPHIC_COLUMNS))
    return out, list(DEMOGRAPHIC_COLUMNS) + extra


def package_release(release: str | Path, nersemble: str | Path | None = None) -> dict[str, str]:
    """Write ``manifest.parquet``, ``README.md`` and ``checksums.sha256`` from the published scan folders; returns
    the release's failed participants, :func:`release_failures` (scan_id → why; the card lists them)."""
    rel = Path(release)
    records = [json.loads((d / RECORD_NAME).read_text()) for d in _scan_dirs(rel)]
    if not records:
        raise ValueError(f"{rel}: no published scan folders (<scan_id>/{RECORD_NAME}); nothing to package — see "
                         f"{SELECTION_NAME} and {FAILURES_DIR}/ for why")
    first, first_cfg = records[0], recorded_config(records[0])[0]
    for r in records[1:]:  # shards run with other options (or versions): one release, one set of options
        diffs = [d.replace("(this build:", f"({first['scan_id']}:")
                 for d in config_differences(recorded_config(r)[0], first_cfg)]
        if diffs:
            more = f" and {len(diffs) - 3} more option(s)" if len(diffs) > 3 else ""
            raise ValueError(f"{rel}: {r['scan_id']} was built with {'; '.join(diffs[:3])}{more} — the subjects of "
                             f"one release are built with one set of options: rebuild one of them before packaging")
    meta, demographics = _subject_metadata(nersemble)
    rows = []
    for r in records:
        d = rel / r["scan_id"]
        files = {f"{r['scan_id']}/{p.name}": sha256_file(p) for p in sorted(d.iterdir()) if p.is_file()}
        q = r.get("quality", {})
        row = {
            "scan_id": r["scan_id"], "scan_path": r["scan_id"], "subject": r["subject"], "sequence": r["sequence"],
            "frame": r["frame"], "views_used": ",".join(r["views_used"]), "n_views": len(r["views_used"]),
            "views_missing": ",".join(r.get("views_missing", {})),
            "coverage_layout": r["coverage_layout"], "coverage_skin": r["coverage_skin"],
            "light_fit": r["light"]["model"], "data_residual_rel": r["light"].get("data_residual_rel", math.nan),
            "light_residual_rel": r["light"].get("light_residual_rel", math.nan),
            "skin_at_bounds_frac": q.get("skin_at_bounds_frac", math.nan),
            "skin_shadow_frac": q.get("skin_shadow_frac", math.nan),
            "quality_flagged": bool(q.get("flagged", False)), "quality_reasons": "; ".join(q.get("reasons", [])),
            "delighter": r["delighter"],
            "upsampler": r["upsampler"], "texture_size_px": r["texture_size_px"], "diffuse_px": r["map_size_px"],
            "specular_px": r["map_size_px"], "normal_px": r["map_size_px"], "files_json": canonical_json(files),
        }
        for col in demographics:
            row[f"meta_{col}"] = meta.get(r["subject"], {}).get(col, "")
        rows.append(row)
    write_table(rel / MANIFEST_NAME, rows, kind=MANIFEST_KIND, schema_version=SCHEMA_VERSION,
                config={"scans": len(rows), "quality_limits": QUALITY_LIMITS})
    selection = _selection_rows(rel)
    excluded = [r for r in selection or [] if not r["selected"]]
    failed = _release_failures(rel, selection)
    damaged = {scan_id_for(r["pid"]) for r in excluded if r.get("failed")}
    unconverted = {sid: why for sid, why in failed.items() if sid not in damaged}
    atomic_write(rel / README_NAME, _card(records, meta, excluded, demographics, unconverted))
    lines = []
    for p in sorted(rel.rglob("*")):
        if p.is_file() and p.name != CHECKSUMS_NAME and not _ignored(p, rel):
            lines.append(f"{sha256_file(p)}  {p.relative_to(rel).as_posix()}")
    atomic_write(rel / CHECKSUMS_NAME, "\n".join(lines) + "\n")
    return failed


def _selection_rows(rel: Path) -> list[dict] | None:
    """``selection.parquet``'s rows, or None when the release has none."""
    return read_table(rel / SELECTION_NAME).to_pylist() if (rel / SELECTION_NAME).is_file() else None


def release_failures(release: str | Path) -> dict[str, str]:
    """scan_id → why, for every participant of the release that failed and has no published scan: the damaged
    downloads of ``selection.parquet`` (``failed``: files there but unreadable) and the conversions recorded in
    ``failures/<scan_id>.json`` (by any shard) of subjects the selection still selects (one excluded since is
    not counted). Sorted by scan_id; empty for a complete release."""
    rel = Path(release)
    return _release_failures(rel, _selection_rows(rel))


def _release_failures(rel: Path, selection: list[dict] | None) -> dict[str, str]:
    """:func:`release_failures` from the selection's rows (None: no ``selection.parquet``, then every
    ``failures/<scan_id>.json`` counts)."""
    published = {d.name for d in _scan_dirs(rel)}
    out: dict[str, str] = {}
    if selection is not None:
        out.update({scan_id_for(r["pid"]): str(r["reason"]) for r in selection if r.get("failed")})
        candidates = sorted({scan_id_for(r["pid"]) for r in selection if r.get("selected")} - set(out))
    else:  # every record but atomic_write's temporaries (.<stem>.<tag>.tmp.json: hidden names, never a scan id)
        folder = rel / FAILURES_DIR
        records = folder.glob("*.json") if folder.is_dir() else ()
        candidates = sorted(f.stem for f in records if not f.name.startswith("."))
    for sid in candidates:
        f = failure_path(rel, sid)
        if not f.is_file():
            continue
        try:
            out[sid] = str(json.loads(f.read_text(encoding="utf-8"))["error"])
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
            out[sid] = f"failed (its record {f} is unreadable: {exc})"
    return {sid: why for sid, why in sorted(out.items()) if sid not in published}


def _ignored(p: Path, rel: Path) -> bool:
    top = p.relative_to(rel).parts[0]
    return top in (STAGING_DIR, FAILURES_DIR)


def verify_release(release: str | Path) -> list[str]:
    """Problems found (empty = valid): manifest readable and of the right kind, every scan loads with
    ``renderers.scan.load_scan``, every file's sha256 matches manifest and checksums, no unlisted files."""
    rel = Path(release)
    problems: list[str] = []
    try:
        table = read_table(rel / MANIFEST_NAME, kind=MANIFEST_KIND, max_schema_version=SCHEMA_VERSION)
    except (OSError, ManifestError) as exc:
        return [f"{rel / MANIFEST_NAME}: {exc}"]
    except Exception as exc:  # noqa: BLE001 - a corrupt parquet raises arrow errors
        return [f"{rel / MANIFEST_NAME}: unreadable ({exc})"]
    if table.num_rows == 0:
        return [f"{rel / MANIFEST_NAME}: the release holds no scans (an empty build is not a release)"]
    listed: dict[str, str] = {}
    for row in table.to_pylist():
        listed.update(json.loads(row["files_json"]))
        try:
            load_scan(rel / row["scan_path"])
        except Exception as exc:  # noqa: BLE001 - report any load failure
            problems.append(f"{row['scan_path']}: does not load as a scan ({exc})")
    sums: dict[str, str] = {}
    if not (rel / CHECKSUMS_NAME).is_file():
        problems.append(f"{CHECKSUMS_NAME}: missing")
    else:
        for lineno, line in enumerate((rel / CHECKSUMS_NAME).read_text().splitlines(), 1):
            if line.strip():
                digest, sep, name = line.partition("  ")
                if not sep or len(digest) != 64:
                    problems.append(f"{CHECKSUMS_NAME}:{lineno}: malformed line (want '<sha256>  <path>')")
                    continue
                sums[name] = digest
    for name in sorted({**sums, **listed}):
        try:
            p = resolve_inside(rel, name)
        except ManifestError as exc:
            problems.append(f"{name}: {exc}")
            continue
        if not p.is_file():
            problems.append(f"{name}: listed but missing")
            continue
        actual = sha256_file(p)
        if name in sums and sums[name] != actual:
            problems.append(f"{name}: sha256 differs from {CHECKSUMS_NAME}")
        if name in listed and listed[name] != actual:
            problems.append(f"{name}: sha256 differs from {MANIFEST_NAME}")
    for p in sorted(rel.rglob("*")):
        if p.is_file() and p.name != CHECKSUMS_NAME and not _ignored(p, rel):
            if p.relative_to(rel).as_posix() not in sums:
                problems.append(f"{p.relative_to(rel).as_posix()}: not listed in {CHECKSUMS_NAME}")
    return problems
