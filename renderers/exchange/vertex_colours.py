"""Meshes with vertex colours and no UVs (PLY, or OBJ without ``vt``) through trimesh: unwrapped with xatlas
(charts 2 texels apart at the bake size), the 8-bit sRGB colours decoded to linear and interpolated over each
triangle into a diffuse map, gutters filled. A mesh with neither UVs nor colours (a range scan: geometry only) is
unwrapped the same way and gets no maps (the scan format's defaults: a uniform grey diffuse albedo), so its
landmarks come from shaded renders of the geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from manifests.imageio import srgb_decode
from renderers.exchange import ScanFormatError
from renderers.exchange.source import MaterialSource, SourceMesh
from renderers.uv_raster import bake_vertex_attribute, fill_gutters, rasterize_uv


def read_vertex_colour_source(path: Path, bake_px: int) -> SourceMesh:
    """PLY (or OBJ without UVs) with vertex colours: unwrapped with xatlas, colours (8-bit sRGB-encoded, decoded to
    linear) interpolated over each triangle into a ``bake_px``² diffuse map. Without colours (geometry only) the
    mesh is unwrapped at ``bake_px`` and no map is made."""
    import trimesh
    import xatlas

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:
        raise ScanFormatError(f"{path}: not a readable mesh ({exc}); re-export it") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ScanFormatError(f"{path}: holds no triangle mesh; export the head as a mesh")
    positions = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    notes = []
    colours = None
    if getattr(mesh.visual, "kind", None) == "vertex":
        colours = np.asarray(mesh.visual.vertex_colors)[:, :3]
    if colours is not None and len(colours) != len(positions):
        raise ScanFormatError(f"{path}: has {len(colours)} vertex colours for {len(positions)} vertices; re-export "
                              "it with one colour per vertex")
    atlas = xatlas.Atlas()
    atlas.add_mesh(positions.astype(np.float32), faces.astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution, pack.padding = int(bake_px), 2  # charts 2 texels apart at the bake's size: no bleeding
    atlas.generate(xatlas.ChartOptions(), pack)
    vmap, indices, uvs = atlas[0]
    vmap = vmap.astype(np.int64)
    indices = indices.astype(np.int64)
    uvs = uvs.astype(np.float64)
    baked: dict[str, np.ndarray] = {}
    if colours is None:
        kind = "geometry"
        notes.append(f"no UVs and no colours (geometry only): unwrapped with xatlas ({int(vmap.size)} UV vertices "
                     f"at {bake_px}x{bake_px}); no maps, so the format's defaults apply (uniform grey diffuse "
                     "albedo) and landmarks come from shaded renders of the geometry")
    else:
        kind = "vertex-colour"
        linear = srgb_decode(colours.astype(np.float32) / 255.0).reshape(-1, 3)
        tri, bary = rasterize_uv(uvs, indices, bake_px)
        baked["diffuse"] = fill_gutters(bake_vertex_attribute(linear[vmap], indices, tri, bary), tri >= 0)
        notes.append(f"no UVs: unwrapped with xatlas ({int(vmap.size)} UV vertices); vertex colours (8-bit sRGB) "
                     f"decoded and baked into a {bake_px}x{bake_px} diffuse map")
    return SourceMesh(format=f"{path.suffix.lower()[1:]}-{kind}", path=path, positions=positions,
                      texcoords=uvs, face_v=vmap[indices], face_vt=indices,
                      face_material=np.zeros(len(indices), np.int64),
                      materials=(MaterialSource(name="geometry only" if colours is None else "vertex colours"),),
                      files=(path,), notes=tuple(notes), baked=baked)
