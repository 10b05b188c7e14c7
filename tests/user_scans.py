"""Scans in *user form*: written the way scanning services and DCC tools export them, by code that does not use
the toolkit's scan writer (``renderers.scan.write_scan``) or its image helpers, so that importing them tests the
importer against an independent writer.

- :func:`write_user_obj`: ``Head.obj`` + ``Head.mtl`` (``map_Kd Head_Diffuse.jpg``, ``map_Ks Head_Spec.jpg``,
  ``norm Head_Normal.png``), any unit, any axes (default millimetres, Z up, face toward −Y), ``vn`` written,
  no landmarks, no skin mask;
- :func:`write_user_glb`: a binary glTF 2.0 (+Y up, face toward +Z, metres as the spec says) with embedded PNG
  ``baseColorTexture``, ``normalTexture`` and ``metallicRoughnessTexture``;
- :func:`write_user_ply`: a binary PLY with 8-bit sRGB vertex colours and no UVs.

Every function takes a :class:`renderers.scan.Scan` (e.g. ``renderers.synth_scan.synth_head(seed)``) in the
toolkit's frame (metres, +Y up, face toward +Z) and returns the path of the mesh file it wrote.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np

AXIS = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding written out (not the toolkit's helper), float in [0, 1]."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_encode_8(linear: np.ndarray) -> np.ndarray:
    """:func:`srgb_encode` to 8 bits."""
    return np.round(srgb_encode(linear) * 255.0).astype(np.uint8)


def world_to_user(points: np.ndarray, up: str, front: str) -> np.ndarray:
    """Toolkit world (x right, +Y up, +Z front) → a user frame whose up axis is ``up`` and whose face looks along
    ``front``: world X, Y, Z go to the user directions up × front, up, front."""
    u, f = np.array(AXIS[up], float), np.array(AXIS[front], float)
    r = np.cross(u, f)
    p = np.asarray(points, np.float64)
    return p[..., 0:1] * r + p[..., 1:2] * u + p[..., 2:3] * f


def obj_lists(scan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions (N, 3) in the scan's original v order, face_v, face_vt) of a split :class:`Scan`."""
    src = np.asarray(scan.source_vertex_ids) if scan.source_vertex_ids is not None else np.arange(len(scan.vertices_m))
    positions = np.zeros((int(src.max()) + 1, 3))
    positions[src] = scan.vertices_m
    return positions, src[np.asarray(scan.faces)], np.asarray(scan.faces)


def _write_image(path: Path, rgb_u: np.ndarray, quality: int = 95) -> None:
    arr = np.ascontiguousarray(rgb_u[..., ::-1]) if rgb_u.ndim == 3 else rgb_u
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
              cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), arr, params):
        raise OSError(f"could not write {path}")


def _vertex_normals(positions: np.ndarray, face_v: np.ndarray) -> np.ndarray:
    cross = np.cross(positions[face_v[:, 1]] - positions[face_v[:, 0]], positions[face_v[:, 2]] - positions[face_v[:, 0]])
    acc = np.zeros_like(positions)
    for k in range(3):
        np.add.at(acc, face_v[:, k], cross)
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-30)


def write_user_obj(scan, folder: str | Path, *, stem: str = "Head", units_per_metre: float = 1000.0,
                   up: str = "+z", front: str = "-y", jpeg_quality: int = 97, normal_bits: int = 16,
                   directx_green: bool = False, write_vn: bool = True, mtl_extra: str = "",
                   materials: int = 1, height: np.ndarray | None = None, bump_multiplier: float | None = None) -> Path:
    """Write ``scan`` as ``<stem>.obj`` + ``<stem>.mtl`` with ``<stem>_Diffuse.jpg`` (sRGB 8-bit JPEG),
    ``<stem>_Spec.jpg`` (plain values) and ``<stem>_Normal.png`` (tangent space, 0.5·n + 0.5, ``normal_bits``
    deep, green flipped when ``directx_green``), positions × ``units_per_metre`` in the frame (``up``, ``front``).

    ``materials=2`` splits the faces into two materials by the u of their first corner (u < 0.5 / u >= 0.5), each
    with its own texture files holding only its half (the other half black), like multi-material exports.
    ``mtl_extra`` is appended to every material (e.g. options a test needs). ``height`` (H, W) in [0, 1] writes a
    bump map instead of the normal map: ``<stem>_Height.png`` (16-bit grey) as ``bump [-bm bump_multiplier]``
    (heights = value × multiplier in the file's units). Returns the OBJ path.
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    positions, face_v, face_vt = obj_lists(scan)
    user = world_to_user(positions, up, front) * units_per_metre
    uvs = np.asarray(scan.uvs, np.float64)
    normals = _vertex_normals(user, face_v)
    diffuse = srgb_encode_8(scan.diffuse_albedo)
    spec = np.round(np.clip(scan.specular_albedo, 0, 1) * 255).astype(np.uint8)
    nmap = np.asarray(scan.normal_map, np.float64).copy()
    if directx_green:
        nmap[..., 1] *= -1
    top = 65535 if normal_bits == 16 else 255
    nenc = np.round((nmap * 0.5 + 0.5) * top).astype(np.uint16 if normal_bits == 16 else np.uint8)
    names = [stem] if materials == 1 else [f"{stem}_{k}" for k in range(materials)]
    face_mat = np.zeros(len(face_v), int)
    if materials == 2:
        face_mat = (uvs[face_vt[:, 0], 0] >= 0.5).astype(int)
    mtl_lines = []
    cols = (np.arange(diffuse.shape[1]) + 0.5) / diffuse.shape[1]
    for k, name in enumerate(names):
        keep = np.ones(diffuse.shape[1], bool) if materials == 1 else ((cols >= 0.5) == bool(k))
        d, s, n = diffuse.copy(), spec.copy(), nenc.copy()
        d[:, ~keep], s[:, ~keep], n[:, ~keep] = 0, 0, 0
        _write_image(out / f"{name}_Diffuse.jpg", d, jpeg_quality)
        _write_image(out / f"{name}_Spec.jpg", s, jpeg_quality)
        if height is None:
            _write_image(out / f"{name}_Normal.png", n)
            relief = f"norm {name}_Normal.png"
        else:
            hmap = np.round(np.clip(np.asarray(height, np.float64), 0, 1) * 65535).astype(np.uint16)
            if materials > 1:  # this material's half only, like the other maps
                hmap[:, ((np.arange(hmap.shape[1]) + 0.5) / hmap.shape[1] >= 0.5) != bool(k)] = 0
            _write_image(out / f"{name}_Height.png", hmap)
            bm = "" if bump_multiplier is None else f"-bm {bump_multiplier:g} "
            relief = f"bump {bm}{name}_Height.png"
        mtl_lines += [f"newmtl {name}", "Ka 1.000 1.000 1.000", "Kd 0.800 0.800 0.800", "Ks 0.500 0.500 0.500",
                      "Ns 250.0", "d 1.0", "illum 2", f"map_Kd {name}_Diffuse.jpg", f"map_Ks {name}_Spec.jpg",
                      relief, mtl_extra, ""]
    (out / f"{stem}.mtl").write_text("# exported by a scanning service\n" + "\n".join(mtl_lines), encoding="utf-8")
    lines = ["# scanning service export", f"mtllib {stem}.mtl", "o Head"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in user]
    lines += [f"vt {u:.7f} {v:.7f}" for u, v in uvs]
    if write_vn:
        lines += [f"vn {x:.5f} {y:.5f} {z:.5f}" for x, y, z in normals]
    for k, name in enumerate(names):
        lines.append(f"usemtl {name}")
        lines.append("s 1")
        sel = np.flatnonzero(face_mat == k)
        fv, ft = face_v[sel] + 1, face_vt[sel] + 1
        if write_vn:
            lines += [f"f {a}/{ta}/{a} {b}/{tb}/{b} {c}/{tc}/{c}" for (a, b, c), (ta, tb, tc) in zip(fv, ft, strict=True)]
        else:
            lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(fv, ft, strict=True)]
    path = out / f"{stem}.obj"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _png_bytes(rgb_u8: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb_u8[..., ::-1]))
    assert ok
    return buf.tobytes()


def write_user_glb(scan, path: str | Path, *, roughness: float = 0.5) -> Path:
    """Write ``scan`` as a binary glTF 2.0 file (glTF frame = the toolkit's: +Y up, +Z front, metres): one
    vertex per (v, vt) corner (glTF has no separate UV indices), TEXCOORD_0 with glTF's v = 0 at the *top* of the
    image, PNG textures embedded, ``roughness`` in the green channel of ``metallicRoughnessTexture``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    pos = np.asarray(scan.vertices_m, np.float32)
    uv = np.asarray(scan.uvs, np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    idx = np.asarray(scan.faces, np.uint32).ravel()
    size = scan.diffuse_albedo.shape[0]
    mr = np.zeros((size, size, 3), np.uint8)
    mr[..., 1] = round(roughness * 255)
    images = [_png_bytes(srgb_encode_8(scan.diffuse_albedo)),
              _png_bytes(np.round((np.asarray(scan.normal_map) * 0.5 + 0.5) * 255).astype(np.uint8)), _png_bytes(mr)]
    chunks = [pos.tobytes(), uv.tobytes(), idx.tobytes(), *images]
    views, blob = [], b""
    for c in chunks:
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(c)})
        blob += c + b"\0" * (-len(c) % 4)
    doc = {
        "asset": {"version": "2.0", "generator": "opendelight tests.user_scans"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": "Head"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                "metallicRoughnessTexture": {"index": 2}},
                       "normalTexture": {"index": 1}}],
        "textures": [{"source": 0}, {"source": 1}, {"source": 2}],
        "images": [{"bufferView": 3 + k, "mimeType": "image/png"} for k in range(3)],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
             "min": pos.min(axis=0).tolist(), "max": pos.max(axis=0).tolist()},
            {"bufferView": 1, "componentType": 5126, "count": len(uv), "type": "VEC2"},
            {"bufferView": 2, "componentType": 5125, "count": int(idx.size), "type": "SCALAR"},
        ],
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    p.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    return p


def subdivided(positions: np.ndarray, uvs: np.ndarray, faces: np.ndarray, levels: int,
               box: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``levels`` rounds of 1-to-4 midpoint subdivision of a mesh with one UV per vertex: the surface is unchanged
    (new vertices lie on the old triangles, their UVs interpolated alike), edges halve per round, winding kept.
    With ``box`` ((2, 3) corners, or (k, 2, 3): several boxes) only the triangles with a corner in one are split
    (T-junctions at its border: the new vertex lies on the neighbour's edge, so the surface has no gap)."""
    pos, uv, f = np.asarray(positions, np.float64), np.asarray(uvs, np.float64), np.asarray(faces, np.int64)
    boxes = None if box is None else np.asarray(box, np.float64).reshape(-1, 2, 3)
    for _ in range(int(levels)):
        split = np.ones(len(f), bool) if boxes is None else np.zeros(len(f), bool)
        for lo, hi in [] if boxes is None else boxes:
            split |= np.any(np.all((pos[f] >= lo) & (pos[f] <= hi), axis=2), axis=1)
        keep, g = f[~split], f[split]
        edges = np.sort(g[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = len(pos) + inv.reshape(-1, 3)  # per face: midpoints of (a b), (b c), (c a)
        pos = np.vstack([pos, pos[uniq].mean(axis=1)])
        uv = np.vstack([uv, uv[uniq].mean(axis=1)])
        a, b, c = g.T
        ab, bc, ca = mid.T
        f = np.concatenate([keep] + [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return pos, uv, f


def median_edge_m(positions: np.ndarray, faces: np.ndarray, box: np.ndarray | None = None) -> float:
    """Median edge length of a triangle mesh (its vertex spacing), in the positions' units; with ``box`` ((2, 3):
    low and high corner) only of the edges whose midpoint lies in it (e.g. the face)."""
    p, f = np.asarray(positions, np.float64), np.asarray(faces, np.int64)
    a, b = p[f], p[f[:, [1, 2, 0]]]
    length = np.linalg.norm(b - a, axis=2).ravel()
    if box is not None:
        mid = ((a + b) / 2.0).reshape(-1, 3)
        length = length[np.all((mid >= box[0]) & (mid <= box[1]), axis=1)]
    return float(np.median(length))


FACE_MARGIN_M = 0.02  # write_user_ply(face_only=True): the dense region reaches this far beyond the landmarks
# write_user_ply(features_only=True): the dense regions, each the box of a group of landmarks (iBUG 0-based) grown
# by FEATURE_MARGIN_M: brows and eyes, nose, lips (the 51 inner landmarks 17-67; the jaw contour stays coarse)
FEATURE_GROUPS = (tuple(range(17, 27)) + tuple(range(36, 48)), tuple(range(27, 36)), tuple(range(48, 68)))
FEATURE_MARGIN_M = 0.005


def face_box(scan) -> np.ndarray:
    """(2, 3) box around the scan's 68 landmarks: where the face's vertex spacing is measured."""
    lm = np.asarray(scan.landmarks68_m, np.float64)
    return np.stack([lm.min(axis=0), lm.max(axis=0)])


def feature_boxes(scan) -> np.ndarray:
    """(3, 2, 3) boxes around the scan's brows and eyes, nose and lips (:data:`FEATURE_GROUPS`), each grown by
    :data:`FEATURE_MARGIN_M`."""
    lm = np.asarray(scan.landmarks68_m, np.float64)
    grow = np.array([[-1.0], [1.0]]) * FEATURE_MARGIN_M
    return np.stack([np.stack([lm[list(g)].min(axis=0), lm[list(g)].max(axis=0)]) + grow for g in FEATURE_GROUPS])


def write_user_ply(scan, path: str | Path, *, units_per_metre: float = 1000.0, up: str = "+z",
                   front: str = "-y", spacing_mm: float | None = None, face_only: bool = False,
                   features_only: bool = False) -> Path:
    """Write ``scan`` as a binary little-endian PLY: 8-bit sRGB vertex colours, triangles; no UVs, no texture.

    Default: one vertex per OBJ ``v`` (welded), its colour the diffuse map's nearest texel at the vertex's UV (the
    head's own ~2 mm vertex spacing). With ``spacing_mm`` the mesh is first subdivided (1-to-4 midpoint rounds,
    the surface unchanged) until its median edge over the face (:func:`face_box`) is at most ``spacing_mm``, as a
    scanner's dense export is, and
    each vertex gets the map bilinearly sampled at its interpolated UV; vertices on UV seams are welded after.
    ``face_only`` subdivides only around the face (:func:`face_box` grown by ``FACE_MARGIN_M``; T-junctions at
    its border), a smaller file for tests whose landmarks see only the face; ``features_only`` only around the
    brows and eyes, the nose and the lips (:func:`feature_boxes`), smaller still, for tests of the inner
    landmarks."""
    if face_only and features_only:
        raise ValueError("write_user_ply: face_only or features_only, not both")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    h, w = scan.diffuse_albedo.shape[:2]
    if spacing_mm is None:
        positions, face_v, face_vt = obj_lists(scan)
        uvs = np.asarray(scan.uvs)
        first_uv = np.zeros((len(positions), 2))
        first_uv[face_v.ravel()] = uvs[face_vt.ravel()]
        cols = np.clip((first_uv[:, 0] * w).astype(int), 0, w - 1)
        rows = np.clip(((1 - first_uv[:, 1]) * h).astype(int), 0, h - 1)
        linear = scan.diffuse_albedo[rows, cols]
    else:
        spacing_m = float(spacing_mm) / 1000.0
        edge = median_edge_m(scan.vertices_m, scan.faces, face_box(scan))
        levels = max(0, int(np.ceil(np.log2(edge / spacing_m)))) if edge > spacing_m else 0
        region = None
        if face_only:
            region = face_box(scan) + np.array([[-1.0], [1.0]]) * FACE_MARGIN_M
        elif features_only:
            region = feature_boxes(scan)
        pos, uv, f = subdivided(scan.vertices_m, scan.uvs, scan.faces, levels, region)
        key = np.round(pos * 1e7).astype(np.int64)  # weld split (seam) vertices at the same place (0.1 um)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        positions, face_v, uv = pos[first], inverse.reshape(-1)[f], uv[first]
        n, cols = len(uv), 1024  # remap wants maps under 32767 rows: the lookups laid out 1024 a row
        pad = -n % cols
        mx = np.pad(uv[:, 0] * w - 0.5, (0, pad)).astype(np.float32).reshape(-1, cols)
        my = np.pad((1.0 - uv[:, 1]) * h - 0.5, (0, pad)).astype(np.float32).reshape(-1, cols)
        linear = cv2.remap(np.asarray(scan.diffuse_albedo, np.float32), mx, my, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)[:n]
    user = (world_to_user(positions, up, front) * units_per_metre).astype(np.float32)
    rgb = srgb_encode_8(linear)
    header = ("ply\nformat binary_little_endian 1.0\ncomment user scan\n"
              f"element vertex {len(user)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(face_v)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    vdt = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
    verts = np.zeros(len(user), vdt)
    verts["p"], verts["c"] = user, rgb
    fdt = np.dtype([("n", "u1"), ("i", "<i4", 3)])
    faces = np.zeros(len(face_v), fdt)
    faces["n"], faces["i"] = 3, face_v
    p.write_bytes(header + verts.tobytes() + faces.tobytes())
    return p


def write_user_range_obj(scan, path: str | Path, *, units_per_metre: float = 1000.0, up: str = "+z",
                         front: str = "-y") -> Path:
    """Write ``scan``'s geometry alone as a range scan exports it: ``v`` and ``f`` lines (no ``vt``, ``vn`` or
    material), positions × ``units_per_metre`` in the frame (``up``, ``front``). Returns the path."""
    positions, face_v, _ = obj_lists(scan)
    user = world_to_user(positions, up, front) * units_per_metre
    lines = ["# range scan export"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in user]
    lines += [f"f {a} {b} {c}" for a, b, c in face_v + 1]
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out
