"""The one scene description that both backends translate (docs/rendering.md, "Scene JSON").

Plain frozen dataclasses with a strict JSON round trip: unknown keys are rejected with an error
that names the key, the section and the file; relative paths resolve against the JSON's folder.
Nothing here is renderer specific: world +Y up, OpenCV cameras and the equirect convention of
docs/conventions.md.

```
{"scan": "<scan folder>",
 "camera": {"width": 128, "height": 128, "K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "world_to_camera": <4x4>},
 "environment": {"hdri": "<.exr or .hdr>", "env_to_world": <3x3>, "exposure": 1.0,
                 "key_light_dir": [x, y, z]},
 "render": {"spp": 64, "seed": 0, "max_bounces": 4, "pixel_filter": "box", "subsurface_mm": 0.0,
            "shadow_pass": false, "denoise": "none"}}
```
(``key_light_dir``, map frame, is optional: absent = computed from the map. ``denoise`` is optional:
absent = ``"none"``, and it is written only when it is not ``"none"``, so scenes without it stay byte-identical.)
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from hdri.sphere import check_rotation
from manifests import atomic_write

Matrix = tuple[tuple[float, ...], ...]
PIXEL_FILTERS = ("box",)
# render.denoise: "none" (the default: unbiased Monte Carlo), "oidn" (Intel Open Image Denoise on the beauty
# only, guided by albedo + normal) or "oidn-demodulated" (OIDN on the beauty divided by a noise-free shading
# model of the first-hit passes, multiplied back after; docs/rendering.md, "Denoising").
DENOISERS = ("none", "oidn", "oidn-demodulated")
# What both backends accept: Cycles' int seed and bounce limit (1024), Blender's largest sample count (2^24).
MAX_SIZE_PX = 16384
MAX_SPP = 1 << 24
MAX_SEED = 2**31 - 1
MAX_BOUNCES = 1024


class SceneError(ValueError):
    """A scene description that cannot be used; the message names the file/key and the fix."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _all_numbers(value: Any) -> bool:
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "iuf"
    if isinstance(value, (list, tuple)):
        return all(_all_numbers(v) for v in value)
    return _is_number(value)


def _integer(value: Any, what: str, lo: int, hi: int) -> int:
    """An integer in [lo, hi]; 128.0, 128.5, true and "128" are refused (exact JSON types)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise SceneError(f"{what} must be an integer in [{lo}, {hi}], got {value!r} ({type(value).__name__})")
    if not lo <= int(value) <= hi:
        raise SceneError(f"{what} must be an integer in [{lo}, {hi}], got {value}")
    return int(value)


def _number(value: Any, what: str) -> float:
    if not _is_number(value) or not np.isfinite(value):
        raise SceneError(f"{what} must be a finite number, got {value!r}")
    return float(value)


def _matrix(value: Any, shape: tuple[int, int], what: str) -> Matrix:
    if not _all_numbers(value):
        raise SceneError(f"{what}: expected a {shape[0]}x{shape[1]} list of numbers, got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{what}: expected a {shape[0]}x{shape[1]} list of numbers") from exc
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise SceneError(f"{what}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {arr.shape}")
    return tuple(tuple(float(x) for x in row) for row in arr)


def _unit_vector(value: Any, what: str) -> tuple[float, float, float]:
    """Three finite numbers with a non-zero length, normalised (left as given when already unit length)."""
    if not isinstance(value, (list, tuple, np.ndarray)) or not _all_numbers(value):
        raise SceneError(f"{what}: expected a list of 3 numbers, got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{what}: expected a list of 3 numbers") from exc
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise SceneError(f"{what}: expected 3 finite numbers, got {value!r}")
    norm = float(np.linalg.norm(arr))
    if norm < 1e-9:
        raise SceneError(f"{what}: the direction must not be the zero vector")
    if abs(norm - 1.0) > 1e-9:  # keep unit input bit-exact so the JSON round trip is stable
        arr = arr / norm
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class CameraSpec:
    """OpenCV pinhole camera: ``K`` (3x3, pixels) and ``world_to_camera`` (4x4 rigid) as nested tuples."""

    width: int
    height: int
    K: Matrix
    world_to_camera: Matrix

    def __post_init__(self) -> None:
        object.__setattr__(self, "width", _integer(self.width, "camera.width", 1, MAX_SIZE_PX))
        object.__setattr__(self, "height", _integer(self.height, "camera.height", 1, MAX_SIZE_PX))
        object.__setattr__(self, "K", _matrix(self.K, (3, 3), "camera.K"))
        object.__setattr__(self, "world_to_camera", _matrix(self.world_to_camera, (4, 4), "camera.world_to_camera"))
        k = self.K_array
        if k[0, 0] <= 0 or k[1, 1] <= 0 or abs(k[0, 1]) > 1e-9 or not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
            raise SceneError("camera.K: expected [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0 (no skew)")
        m = self.world_to_camera_array
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise SceneError("camera.world_to_camera: last row must be [0, 0, 0, 1]")
        try:
            check_rotation(m[:3, :3], atol=1e-5)
        except ValueError as exc:
            raise SceneError("camera.world_to_camera: the upper 3x3 must be a proper rotation (rigid transform)") from exc

    @property
    def K_array(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64)

    @property
    def world_to_camera_array(self) -> np.ndarray:
        return np.asarray(self.world_to_camera, dtype=np.float64)

    def square_pixel_K(self, backend: str) -> np.ndarray:
        """``K`` (3x3 float64) for a renderer that takes one focal length (both backends): ValueError naming
        ``backend`` unless fx == fy (to 1e-6 relative)."""
        k = self.K_array
        if not math.isclose(k[0, 0], k[1, 1], rel_tol=1e-6):
            raise ValueError(f"{backend} backend needs square pixels (fx == fy), got fx={k[0, 0]}, fy={k[1, 1]}")
        return k

    @property
    def camera_to_world_array(self) -> np.ndarray:
        m = self.world_to_camera_array
        out = np.eye(4)
        out[:3, :3] = m[:3, :3].T
        out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
        return out

    @property
    def position_m(self) -> np.ndarray:
        """Camera centre in world coordinates, shape (3,)."""
        return self.camera_to_world_array[:3, 3]


@dataclass(frozen=True)
class EnvironmentSpec:
    """Equirect map (``.exr``/``.hdr``) placed by ``env_to_world``; ``exposure`` scales the rendered radiance.

    ``key_light_dir`` (unit 3-vector in the *map* frame, optional) is the direction toward the map's key
    light used by the shadow-mask pass; ``None`` means "compute it from the map with
    ``hdri.frequency.key_light``" (the HDRI library's ``key_light_dir`` column holds the same value).
    """

    hdri: Path
    env_to_world: Matrix = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    exposure: float = 1.0
    key_light_dir: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "hdri", Path(self.hdri))
        rot = _matrix(self.env_to_world, (3, 3), "environment.env_to_world")
        try:
            check_rotation(rot, atol=1e-5)
        except ValueError as exc:
            raise SceneError("environment.env_to_world: not a proper rotation (orthonormal, det +1); "
                             "give a 3x3 rotation") from exc
        object.__setattr__(self, "env_to_world", rot)
        exposure = _number(self.exposure, "environment.exposure")
        if not exposure > 0:
            raise SceneError(f"environment.exposure must be a positive number, got {self.exposure}")
        object.__setattr__(self, "exposure", exposure)
        if self.key_light_dir is not None:
            object.__setattr__(self, "key_light_dir", _unit_vector(self.key_light_dir, "environment.key_light_dir"))

    @property
    def env_to_world_array(self) -> np.ndarray:
        return np.asarray(self.env_to_world, dtype=np.float64)


@dataclass(frozen=True)
class RenderSpec:
    """Sampling settings. ``max_bounces`` counts scattering events (1 = direct lighting only).

    ``pixel_filter`` is ``"box"`` (one-pixel box, the only filter both backends implement identically).
    ``subsurface_mm`` > 0 replaces Lambertian diffuse by Cycles' random-walk subsurface scattering with
    mean free paths ``subsurface_mm * (1.0, 0.2, 0.1)`` mm (R, G, B); Blender only (Mitsuba refuses it),
    for production renders; 0 (the default) keeps the shared material.
    ``denoise`` is ``"none"`` (the default), ``"oidn"`` (the beauty image is denoised by Intel Open Image
    Denoise with albedo + normal guides: Cycles' built-in OIDN; Mitsuba through ``mitsuba-oidn``) or
    ``"oidn-demodulated"`` (the beauty divided by a noise-free shading model of the first-hit passes is denoised,
    then multiplied back); the albedo, mask, alpha, normal and shadow passes are never denoised
    (docs/rendering.md, "Denoising").
    """

    spp: int = 64
    seed: int = 0
    max_bounces: int = 4
    pixel_filter: str = "box"
    subsurface_mm: float = 0.0
    shadow_pass: bool = False
    denoise: str = "none"

    def __post_init__(self) -> None:
        if not isinstance(self.denoise, str) or self.denoise not in DENOISERS:
            raise SceneError(f"render.denoise must be one of {list(DENOISERS)}, got {self.denoise!r} "
                             "(\"none\" renders without a denoiser)")
        if not isinstance(self.shadow_pass, (bool, np.bool_)):
            raise SceneError(f"render.shadow_pass must be true or false, got {self.shadow_pass!r}")
        object.__setattr__(self, "shadow_pass", bool(self.shadow_pass))
        for name, hi in (("spp", MAX_SPP), ("seed", MAX_SEED), ("max_bounces", MAX_BOUNCES)):
            object.__setattr__(self, name, _integer(getattr(self, name), f"render.{name}", 0 if name == "seed" else 1, hi))
        if not _is_number(self.subsurface_mm) or not (np.isfinite(self.subsurface_mm) and self.subsurface_mm >= 0):
            raise SceneError(f"render.subsurface_mm must be a number >= 0, got {self.subsurface_mm!r}")
        object.__setattr__(self, "subsurface_mm", float(self.subsurface_mm))
        if not isinstance(self.pixel_filter, str) or self.pixel_filter not in PIXEL_FILTERS:
            raise SceneError(f"render.pixel_filter must be one of {PIXEL_FILTERS}, got {self.pixel_filter!r}")


@dataclass(frozen=True)
class Scene:
    """A scan folder seen by a camera under an environment map."""

    scan: Path
    camera: CameraSpec
    environment: EnvironmentSpec
    render: RenderSpec = field(default_factory=RenderSpec)

    def __post_init__(self) -> None:
        object.__setattr__(self, "scan", Path(self.scan))


# --------------------------------------------------------------------------- JSON


def _section(cls: type, data: Any, name: str, source: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise SceneError(f"{source}: '{name}' must be an object")
    allowed = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise SceneError(f"{source}: unknown key(s) {unknown} in '{name}'; allowed: {sorted(allowed)}")
    return dict(data)


def _resolve(path: str, base_dir: Path | None) -> Path:
    p = Path(os.path.expanduser(path))
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    return p


def scene_from_dict(data: Any, base_dir: str | os.PathLike[str] | None = None, source: str = "scene") -> Scene:
    """Build a :class:`Scene` from parsed JSON; relative paths resolve against ``base_dir``."""
    base = Path(base_dir) if base_dir is not None else None
    top = _section(Scene, data, "scene", source)
    try:
        cam = CameraSpec(**_section(CameraSpec, top["camera"], "camera", source))
        env_d = _section(EnvironmentSpec, top["environment"], "environment", source)
        if not isinstance(env_d.get("hdri"), str):
            raise SceneError(f"{source}: environment.hdri must be a path string")
        env_d["hdri"] = _resolve(env_d["hdri"], base)
        if env_d.get("key_light_dir", 0) is None:  # explicit null = computed from the map
            del env_d["key_light_dir"]
        env = EnvironmentSpec(**env_d)
        rnd = RenderSpec(**_section(RenderSpec, top.get("render", {}), "render", source))
        if not isinstance(top["scan"], str):
            raise SceneError(f"{source}: 'scan' must be a path string (the scan folder)")
        return Scene(scan=_resolve(top["scan"], base), camera=cam, environment=env, render=rnd)
    except KeyError as exc:
        raise SceneError(f"{source}: missing required key {exc.args[0]!r}") from exc
    except TypeError as exc:  # missing dataclass arguments
        raise SceneError(f"{source}: {exc}") from exc
    except SceneError as exc:
        msg = str(exc)
        raise SceneError(msg if msg.startswith(source) else f"{source}: {msg}") from exc


def _path_str(p: Path, base_dir: Path | None) -> str:
    if base_dir is not None:
        try:
            return Path(os.path.relpath(p.resolve(), base_dir.resolve())).as_posix()
        except ValueError:  # different drives
            pass
    return p.as_posix()


def scene_to_dict(scene: Scene, base_dir: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """JSON-ready dict; with ``base_dir`` paths are written relative to it."""
    base = Path(base_dir) if base_dir is not None else None
    c, e, r = scene.camera, scene.environment, scene.render
    env: dict[str, Any] = {"hdri": _path_str(e.hdri, base), "env_to_world": [list(row) for row in e.env_to_world],
                           "exposure": e.exposure}
    if e.key_light_dir is not None:  # absent = computed from the map
        env["key_light_dir"] = list(e.key_light_dir)
    render = {"spp": int(r.spp), "seed": int(r.seed), "max_bounces": int(r.max_bounces),
              "pixel_filter": r.pixel_filter, "subsurface_mm": r.subsurface_mm, "shadow_pass": r.shadow_pass}
    if r.denoise != "none":  # absent = "none": scenes without a denoiser keep their bytes (and hashes)
        render["denoise"] = r.denoise
    return {
        "scan": _path_str(scene.scan, base),
        "camera": {"width": int(c.width), "height": int(c.height), "K": [list(row) for row in c.K],
                   "world_to_camera": [list(row) for row in c.world_to_camera]},
        "environment": env,
        "render": render,
    }


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """Read a scene JSON file (relative paths resolve against its folder)."""
    p = Path(path)
    if not p.is_file():
        raise SceneError(f"{p}: no such scene file")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise SceneError(f"{p}: not UTF-8 text (byte {exc.start}); save the scene JSON as UTF-8") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"{p}: not valid JSON ({exc})") from exc
    return scene_from_dict(data, base_dir=p.parent, source=str(p))


def check_scene_inputs(scene: Scene, source: str | os.PathLike[str]) -> None:
    """The scan folder and the HDRI that ``scene`` (read from ``source``) names exist (before any work)."""
    if not scene.scan.is_dir():
        raise SceneError(f"{source}: scan {scene.scan} is not a folder; fix 'scan' (relative paths start at the JSON's folder)")
    if not scene.environment.hdri.is_file():
        raise SceneError(f"{source}: environment.hdri {scene.environment.hdri} does not exist; "
                         "fix the path (relative paths start at the JSON's folder)")


def write_scene(scene: Scene, path: str | os.PathLike[str], relative: bool = True) -> str:
    """Write ``scene`` as JSON (paths relative to the file's folder when ``relative``); returns sha256."""
    p = Path(path)
    data = scene_to_dict(scene, base_dir=p.parent if relative else None)
    return atomic_write(p, json.dumps(data, indent=2) + "\n")
