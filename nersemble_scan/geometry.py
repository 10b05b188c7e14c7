"""Per-subject geometry: find and load the user's mesh, clean it (pymeshlab), give it UVs (xatlas), orient it.

The mesh is an input (any reconstruction in the NeRSemble world frame, OBJ or PLY, metres). A mesh that already
has UVs is kept as is (cleaning would invalidate its layout); one without UVs is cleaned (duplicate vertices and
faces, unreferenced vertices, non-manifold edges/vertices, components below ``min_component_fraction`` of the
faces) and unwrapped with xatlas. The scan frame (+Y up, face toward +Z, docs/conventions.md) comes from the
landmarks (:func:`face_frame`: eye to eye, mouth to eyes); without landmarks from the rig (:func:`rig_frame`: mean
camera up, toward the mean camera centre — tilted when the rig's rows look up or down unevenly).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from renderers.exchange.obj import read_obj
from renderers.mesh import seam_continuous_normals, split_seams

log = logging.getLogger(__name__)

MESH_EXTS = (".obj", ".ply")


@dataclass(frozen=True)
class SubjectMesh:
    """Seam-split mesh in the NeRSemble world frame: ``vertices_m`` (V, 3), ``faces`` (F, 3), ``uvs`` (V, 2),
    ``normals`` (V, 3), ``source_vertex_ids`` (V,); ``landmarks68`` (68,) source-vertex ids or None; ``notes``."""

    vertices_m: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    normals: np.ndarray
    source_vertex_ids: np.ndarray
    landmarks68: np.ndarray | None
    notes: tuple[str, ...]


def find_geometry(geometry_dir: str | Path, pid: int) -> Path:
    """``GEOM/<pid:03d>.{obj,ply}`` or ``GEOM/<pid:03d>/mesh.{obj,ply}``."""
    g = Path(geometry_dir)
    names = [g / f"{int(pid):03d}{e}" for e in MESH_EXTS] + [g / f"{int(pid):03d}" / f"mesh{e}" for e in MESH_EXTS]
    for p in names:
        if p.is_file():
            return p
    raise FileNotFoundError(f"{g}: no mesh for participant {int(pid):03d} (expected {names[0].name} or "
                            f"{int(pid):03d}/mesh.obj); run your reconstruction first")


def _landmarks_file(mesh_path: Path) -> Path:
    return mesh_path.with_name(mesh_path.stem + ".landmarks.json") if mesh_path.stem != "mesh" else \
        mesh_path.with_name("landmarks.json")


def clean_mesh(positions: np.ndarray, faces: np.ndarray, min_component_fraction: float = 0.01,
               ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """pymeshlab cleaning; returns (positions, faces, notes)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(positions, np.float64), face_matrix=np.asarray(faces, np.int32)))
    before = (ms.current_mesh().vertex_number(), ms.current_mesh().face_number())
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_remove_connected_component_by_face_number(mincomponentsize=max(1, int(min_component_fraction * before[1])))
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    after = (m.vertex_number(), m.face_number())
    note = f"pymeshlab cleaning: {before[0]} vertices/{before[1]} faces -> {after[0]}/{after[1]}"
    log.info(note)
    return np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64), [note]


def unwrap(positions: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """xatlas UVs: returns OBJ-level (positions, texcoords, face_v, face_vt)."""
    import xatlas

    vmapping, indices, uvs = xatlas.parametrize(np.asarray(positions, np.float32), np.asarray(faces, np.uint32))
    return (np.asarray(positions, np.float64), np.asarray(uvs, np.float64),
            np.asarray(vmapping, np.int64)[np.asarray(indices, np.int64)], np.asarray(indices, np.int64))


def load_subject_mesh(path: str | Path, *, clean: str = "auto", min_component_fraction: float = 0.01) -> SubjectMesh:
    """Load a mesh; ``clean``: ``auto`` (clean + unwrap only when it has no UVs), ``always`` (clean and re-unwrap),
    ``never``. Landmarks (68 vertex ids, iBUG order) come from ``<stem>.landmarks.json`` beside it, if present, and
    are kept only while the vertex list is unchanged."""
    p = Path(path)
    notes: list[str] = []
    has_uv = False
    if p.suffix.lower() == ".obj":
        try:
            obj = read_obj(p)
            positions, texcoords, face_v, face_vt = obj.positions, obj.texcoords, obj.face_v, obj.face_vt
            has_uv = True
        except Exception as exc:  # noqa: BLE001 - no vt lines: load with trimesh instead
            if "texture coordinates" not in str(exc):
                raise
    if not has_uv:
        import trimesh

        tm = trimesh.load(p, force="mesh", process=False)
        positions, face_v = np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64)
    extent = float(np.max(positions.max(0) - positions.min(0)))
    if extent > 10.0:
        raise ValueError(f"{p}: bounding box {extent:.4g} units; NeRSemble meshes are in metres (scale by 0.001)")
    landmarks = None
    lm_path = _landmarks_file(p)
    if lm_path.is_file():
        ids = json.loads(lm_path.read_text())
        ids = ids.get("landmarks68", ids) if isinstance(ids, dict) else ids
        landmarks = np.asarray(ids, np.int64)
        if landmarks.shape != (68,) or landmarks.min() < 0 or landmarks.max() >= len(positions):
            raise ValueError(f"{lm_path}: expected 68 vertex indices into {p.name}")
    if (not has_uv and clean != "never") or clean == "always":
        n0 = len(positions)
        positions, face_v, cnotes = clean_mesh(positions, face_v, min_component_fraction)
        notes += cnotes
        if landmarks is not None and len(positions) != n0:
            log.warning("%s: cleaning changed the vertex list; dropping its landmark ids", p)
            landmarks = None
        has_uv = False
    if not has_uv:
        positions, texcoords, face_v, face_vt = unwrap(positions, face_v)
        notes.append("UVs from xatlas")
    else:
        notes.append("UVs from the input mesh")
    vertices, uvs, faces, src = split_seams(positions, texcoords, face_v, face_vt)
    normals = seam_continuous_normals(vertices, faces, src)
    return SubjectMesh(vertices, faces, uvs, normals, src, landmarks, tuple(notes))


def rig_frame(camera_centres: np.ndarray, camera_up: np.ndarray, mesh_centre: np.ndarray) -> np.ndarray:
    """4x4 world→scan transform: origin at ``mesh_centre``, +Y = mean camera up, +Z toward the mean camera centre."""
    up = np.mean(camera_up, axis=0)
    up /= np.linalg.norm(up)
    fwd = np.mean(camera_centres, axis=0) - mesh_centre
    fwd -= up * (fwd @ up)
    if np.linalg.norm(fwd) < 1e-9:
        raise ValueError("cameras are not on one side of the head: cannot tell where the face looks")
    fwd /= np.linalg.norm(fwd)
    x = np.cross(up, fwd)
    rot = np.stack([x, up, fwd])  # rows: scan axes in world coordinates
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ mesh_centre
    return out


def face_frame(landmarks68_m: np.ndarray, vertices_m: np.ndarray) -> np.ndarray:
    """4x4 world→scan transform from 68 iBUG landmarks (world metres): +X from the subject's right eye (36–41) to the
    left eye (42–47), +Y from the mouth (48–59) toward the eyes (made orthogonal to X), +Z = X × Y (out of the face);
    origin at the centre of the mesh's bounding box in those axes (the head, not the world origin)."""
    lm = np.asarray(landmarks68_m, np.float64)
    right, left, mouth = lm[36:42].mean(0), lm[42:48].mean(0), lm[48:60].mean(0)
    x = left - right
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("landmarks: the two eyes coincide; cannot build the face frame")
    x /= np.linalg.norm(x)
    y = 0.5 * (left + right) - mouth
    y -= x * (y @ x)
    if np.linalg.norm(y) < 1e-6:
        raise ValueError("landmarks: the mouth lies on the eye line; cannot build the face frame")
    y /= np.linalg.norm(y)
    rot = np.stack([x, y, np.cross(x, y)])  # rows: scan axes in world coordinates
    local = np.asarray(vertices_m, np.float64) @ rot.T
    centre = rot.T @ (0.5 * (local.min(0) + local.max(0)))
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ centre
    return out
