"""glTF 2.0 / GLB scans through trimesh: each mesh primitive (node transforms applied) is one material with its
``baseColorTexture`` (× ``baseColorFactor``), ``normalTexture`` and ``metallicRoughnessTexture`` (roughness =
green channel × ``roughnessFactor``); vertices split at UV seams are welded. glTF's own axes: +Y up, +Z front."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

from renderers.exchange import ScanFormatError
from renderers.exchange.source import MapSource, MaterialSource, SourceMesh
from renderers.exchange.textures import Texture, make_texture


def _pil_texture(image: Any, label: str) -> Callable[[], Texture]:
    """A loader of one texture trimesh decoded (a PIL image: 8-bit, or 16-bit as mode I;16 / I)."""

    def load() -> Texture:
        arr = np.asarray(image)
        if arr.dtype in (np.int32, np.int64) and arr.size and 0 <= arr.min() and arr.max() <= 65535:
            arr = arr.astype(np.uint16)
        return make_texture(Path(label), arr)

    return load


def _gltf_files(path: Path) -> list[Path]:
    files = [path]
    if path.suffix.lower() == ".gltf":
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ScanFormatError(f"{path}: not valid glTF JSON ({exc}); re-export it") from exc
        for item in [*doc.get("buffers", []), *doc.get("images", [])]:
            uri = item.get("uri") if isinstance(item, dict) else None
            if isinstance(uri, str) and not uri.startswith("data:"):
                ref = path.parent / uri
                if not ref.is_file():
                    raise ScanFormatError(f"{path}: references {uri!r}, which is missing; put it beside the file")
                files.append(ref)
    return files


def read_gltf_source(path: Path) -> SourceMesh:
    """glTF 2.0 / GLB through trimesh: every mesh primitive (node transforms applied) is one material with its
    ``baseColorTexture``, ``normalTexture`` and ``metallicRoughnessTexture`` (roughness = green channel)."""
    import trimesh

    files = _gltf_files(path)
    try:
        scene = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise ScanFormatError(f"{path}: not a readable glTF/GLB ({exc}); re-export it") from exc
    meshes = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh)]
    if not meshes:
        raise ScanFormatError(f"{path}: holds no triangle mesh; export the head as a mesh")
    pos_all, uv_all, faces_all, mats, fmat = [], [], [], [], []
    offset = 0
    notes = []
    for k, mesh in enumerate(meshes):
        uv = getattr(mesh.visual, "uv", None)
        if uv is None or len(uv) != len(mesh.vertices):
            raise ScanFormatError(f"{path}: mesh {k} has no TEXCOORD_0; export the head with UVs")
        mat = getattr(mesh.visual, "material", None)
        maps: dict[str, MapSource] = {}
        constant = None
        rough_const = None
        label = f"{path.name}#mesh{k}"
        if mat is not None:
            base = getattr(mat, "baseColorTexture", None)
            factor = getattr(mat, "baseColorFactor", None)
            f = None if factor is None else np.asarray(factor, np.float64)[:3]
            if f is not None and f.max() > 1.0:  # trimesh keeps factors as 0-255 integers
                f = f / 255.0
            if base is not None:
                scale = 1.0 if f is None else float(np.mean(f))
                if f is not None and not np.allclose(f, f[0]):
                    notes.append(f"{label}: baseColorFactor {f.tolist()} applied as its mean {scale:.4g}")
                maps["diffuse"] = MapSource(label=f"{label}.baseColorTexture", load=_pil_texture(base, label),
                                            key=f"{label}.base", scale=scale)
            elif f is not None:
                constant = tuple(float(x) for x in f)
            normal = getattr(mat, "normalTexture", None)
            if normal is not None:
                maps["normal"] = MapSource(label=f"{label}.normalTexture", load=_pil_texture(normal, label),
                                           key=f"{label}.normal")
            mr = getattr(mat, "metallicRoughnessTexture", None)
            rf = getattr(mat, "roughnessFactor", None)
            if mr is not None:
                maps["roughness"] = MapSource(label=f"{label}.metallicRoughnessTexture (G)",
                                              load=_pil_texture(mr, label), key=f"{label}.mr", channel=1,
                                              scale=1.0 if rf is None else float(rf))
            elif rf is not None:
                rough_const = float(rf)
        mats.append(MaterialSource(name=label, maps=maps, diffuse_constant=constant, roughness_constant=rough_const))
        pos_all.append(np.asarray(mesh.vertices, np.float64))
        uv_all.append(np.asarray(uv, np.float64))
        faces_all.append(np.asarray(mesh.faces, np.int64) + offset)
        fmat.append(np.full(len(mesh.faces), k, np.int64))
        offset += len(mesh.vertices)
    positions = np.concatenate(pos_all)
    welded, inverse = np.unique(positions, axis=0, return_inverse=True)  # glTF splits vertices at UV seams
    inverse = inverse.reshape(-1)
    faces = np.concatenate(faces_all)
    notes.append(f"{positions.shape[0]} glTF vertices welded into {welded.shape[0]} positions (split at UV seams)")
    return SourceMesh(format="gltf", path=path, positions=welded, texcoords=np.concatenate(uv_all),
                      face_v=inverse[faces], face_vt=faces, face_material=np.concatenate(fmat),
                      materials=tuple(mats), files=tuple(files), notes=tuple(notes), file_axes=("+y", "+z"))

