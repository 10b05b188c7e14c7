"""The validated record every scan reader produces (``renderers.scan_import`` consumes it): the mesh in file
units and file axes, its UV layout, its materials with their texture maps (loaded on demand), the source files
and notes of what the reader did."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from renderers.exchange.textures import Texture, read_texture


@dataclass(frozen=True)
class MapSource:
    """One texture of one material: ``load()`` gives the :class:`Texture`; ``label`` names it in messages and in
    the record; ``channel`` picks one channel (roughness); ``scale`` multiplies the decoded values (glTF factors,
    MTL ``-bm`` for normals)."""

    label: str
    load: Callable[[], Texture]
    key: str  # identity: two materials naming the same file share it
    channel: int | None = None
    scale: float = 1.0
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class MaterialSource:
    name: str
    maps: dict[str, MapSource] = field(default_factory=dict)  # kind → map ("diffuse", "specular", "roughness", "normal")
    diffuse_constant: tuple[float, float, float] | None = None  # linear
    roughness_constant: float | None = None


@dataclass(frozen=True)
class SourceMesh:
    """What a reader found, in file units and file axes. ``face_material`` (F,) indexes ``materials``."""

    format: str
    path: Path
    positions: np.ndarray
    texcoords: np.ndarray
    face_v: np.ndarray
    face_vt: np.ndarray
    face_material: np.ndarray
    materials: tuple[MaterialSource, ...]
    files: tuple[Path, ...]
    notes: tuple[str, ...] = ()
    file_axes: tuple[str, str] | None = None  # (up, front) the format defines (glTF: +Y up, +Z front)
    baked: dict[str, np.ndarray] = field(default_factory=dict)  # kind → linear map made by the reader (bakes)




def file_texture(path: Path) -> Callable[[], Texture]:
    return lambda: read_texture(path)

