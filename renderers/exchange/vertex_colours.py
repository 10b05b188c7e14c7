"""Meshes without a UV layout of their own (PLY, or OBJ without ``vt``) through trimesh: unwrapped with xatlas
(charts 2 texels apart at the bake size), vertex or face colours (8-bit sRGB) decoded to linear and baked into a
diffuse map (vertex colours interpolated over each triangle, a face's colour over its texels), gutters filled. A
mesh with neither UVs nor colours (``visual.kind is None``: a range scan, geometry only) is unwrapped the same way
and gets no maps (the scan format's defaults: a uniform grey diffuse albedo), so its landmarks come from shaded
renders of the geometry. A PLY with UVs (``texture_u``/``texture_v``, ``u``/``v`` or ``s``/``t``) is read as a
textured mesh when its header names the texture (``comment TextureFile``, found as an MTL's textures are:
backslashes, an absolute path falling back to the name beside the PLY) and the file is there; with vertex colours
and no texture named, the colours are baked as above (the UVs ignored, noted); otherwise it is refused, naming the
fix."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from manifests.imageio import srgb_decode
from renderers.exchange import ScanFormatError
from renderers.exchange.mtl import resolve_texture
from renderers.exchange.source import MapSource, MaterialSource, SourceMesh, file_texture
from renderers.uv_raster import bake_vertex_attribute, fill_gutters, rasterize_uv


def read_vertex_colour_source(path: Path, bake_px: int) -> SourceMesh:
    """PLY (or OBJ without UVs) by what trimesh finds on it (``visual.kind``): vertex colours (interpolated over each
    triangle) or face colours (each over its triangle's texels), 8-bit sRGB decoded to linear, baked into a
    ``bake_px``² diffuse map on an xatlas layout; nothing (``None``: geometry only), unwrapped at ``bake_px`` with no
    map; UVs (``texture``), read as a textured PLY (:func:`_textured_ply_source`), or without a texture named but
    with vertex colours (trimesh keeps them in ``vertex_attributes['color']``) baked as vertex colours, else refused."""
    import trimesh
    import xatlas

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:
        raise ScanFormatError(f"{path}: not a readable mesh ({exc}); re-export it") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ScanFormatError(f"{path}: holds no triangle mesh; export the head as a mesh")
    kind = getattr(mesh.visual, "kind", None)
    notes = []
    uv_colours = None
    if kind == "texture":
        uv_colours = getattr(mesh, "vertex_attributes", {}).get("color")
        if _ply_texture_names(path) != ([], False) or uv_colours is None:
            return _textured_ply_source(path, mesh)
        kind = "vertex"  # UVs and vertex colours, no texture named: the colours are the surface's, baked as below
        notes.append("UVs and vertex colours but no texture named (no 'comment TextureFile'): the UVs are ignored, "
                     "the vertex colours baked on a new layout")
    positions = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if kind == "vertex":
        # trimesh keeps a UV PLY's colours as stored (uchar 0-255 or float 0-1): to_rgba makes them 8-bit, as
        # visual.vertex_colors does for a PLY without UVs
        raw = mesh.visual.vertex_colors if uv_colours is None else trimesh.visual.color.to_rgba(uv_colours)
        colours = np.asarray(raw)[:, :3]
        if len(colours) != len(positions):
            raise ScanFormatError(f"{path}: has {len(colours)} vertex colours for {len(positions)} vertices; "
                                  "re-export it with one colour per vertex")
    elif kind == "face":
        colours = np.asarray(mesh.visual.face_colors)[:, :3]
        if len(colours) != len(faces):
            raise ScanFormatError(f"{path}: has {len(colours)} face colours for {len(faces)} triangles; re-export "
                                  "it with one colour per face (or per vertex)")
    elif kind is None:
        colours = None
    else:
        raise ScanFormatError(f"{path}: its colours or texture ({kind}) are not read; export OBJ+MTL or GLB")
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
        if len(indices) != len(faces):  # xatlas keeps the triangles, in order; a face colour needs that
            raise ScanFormatError(f"{path}: the unwrap changed the triangle count ({len(faces)} -> {len(indices)}); "
                                  "export OBJ+MTL or GLB")
        linear = srgb_decode(colours.astype(np.float32) / 255.0).reshape(-1, 3)
        tri, bary = rasterize_uv(uvs, indices, bake_px)
        if kind == "vertex":
            kind, what = "vertex-colour", "vertex colours (8-bit sRGB) decoded and interpolated"
            image = bake_vertex_attribute(linear[vmap], indices, tri, bary)
        else:
            kind, what = "face-colour", "face colours (8-bit sRGB) decoded, each over its triangle's texels,"
            image = np.where((tri >= 0)[..., None], linear[np.maximum(tri, 0)], np.float32(0.0)).astype(np.float32)
        baked["diffuse"] = fill_gutters(image, tri >= 0)
        notes.append(f"no UVs: unwrapped with xatlas ({int(vmap.size)} UV vertices); {what} baked into a "
                     f"{bake_px}x{bake_px} diffuse map")
    return SourceMesh(format=f"{path.suffix.lower()[1:]}-{kind}", path=path, positions=positions,
                      texcoords=uvs, face_v=vmap[indices], face_vt=indices,
                      face_material=np.zeros(len(indices), np.int64),
                      materials=(MaterialSource(name="geometry only" if colours is None else kind.replace("-", " ") + "s"),),
                      files=(path,), notes=tuple(notes), baked=baked)


def _ply_texture_names(path: Path) -> tuple[list[str], bool]:
    """The files the PLY header names in ``comment TextureFile NAME`` (the convention of MeshLab and scanners), in
    header order, and whether it declares a ``texnumber`` property (a face's texture page, Metashape-style)."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    names, texnumber = [], False
    for raw in head.split(b"end_header", 1)[0].decode("latin-1").splitlines():
        words = raw.split(None, 2)
        if len(words) == 3 and words[0] == "comment" and words[1].lower() == "texturefile":
            names.append(words[2].strip())
        elif words and words[0] == "property" and words[-1].split()[-1].lower() == "texnumber":
            texnumber = True
    return names, texnumber


def _texnumber_values(mesh: object) -> np.ndarray:
    """The distinct face ``texnumber`` values trimesh kept from the PLY (its ``_ply_raw`` metadata); some exporters
    always write the property, all 0, for a single texture."""
    raw = getattr(mesh, "metadata", {}).get("_ply_raw", {}).get("face", {}).get("data", {})
    try:
        values = np.asarray(raw["texnumber"]).reshape(-1)
    except (KeyError, TypeError, ValueError):
        return np.array([-1], np.int64)  # declared but not read back: refused as before (it cannot be checked)
    return np.unique(values.astype(np.int64))


def _textured_ply_source(path: Path, mesh: object) -> SourceMesh:
    """A PLY with per-vertex (or per-corner) UVs and the texture its header names: one material, diffuse map."""
    names, texnumber = _ply_texture_names(path)
    pages_used = _texnumber_values(mesh) if texnumber else np.zeros(0, np.int64)
    if len(names) > 1 or len(pages_used) > 1 or (len(pages_used) == 1 and pages_used[0] >= max(len(names), 1)):
        pages = (f"{len(names)} textures ({', '.join(names)})" if len(names) > 1 else
                 f"a per-face texnumber (pages {', '.join(map(str, pages_used))} for {len(names)} texture)")
        raise ScanFormatError(f"{path}: its header names {pages}: texture pages per face are not read (every face "
                              "would be sampled from the first); export OBJ+MTL or GLB, or bake to one texture")
    name = names[0] if names else None
    if name is None:
        raise ScanFormatError(f"{path}: has UVs but names no texture (no 'comment TextureFile' in the header) and has "
                              "no vertex colours; add the texture's comment, or export OBJ+MTL or GLB")
    texture, resolved = resolve_texture(name, path, str(path), "comment TextureFile", beside="the PLY",
                                        named_in="the PLY header")
    vertices = np.asarray(mesh.vertices, np.float64)  # type: ignore[attr-defined]
    faces = np.asarray(mesh.faces, np.int64)  # type: ignore[attr-defined]
    uvs = np.asarray(mesh.visual.uv, np.float64)  # type: ignore[attr-defined]
    welded, inverse = np.unique(vertices, axis=0, return_inverse=True)  # trimesh splits vertices at UV seams
    diffuse = MapSource(label=name, load=file_texture(texture), key=str(texture))
    return SourceMesh(format="ply-texture", path=path, positions=welded, texcoords=uvs,
                      face_v=inverse.reshape(-1)[faces], face_vt=faces,
                      face_material=np.zeros(len(faces), np.int64),
                      materials=(MaterialSource(name=name, maps={"diffuse": diffuse}),), files=(path, texture),
                      notes=(f"UVs and texture {name!r} (comment TextureFile) read as a textured mesh",
                             *([resolved] if resolved else [])))
