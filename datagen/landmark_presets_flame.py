"""The FLAME topology preset's data: iBUG-68 vertex ids on FLAME's mesh and a topology fingerprint (issue 19).

FLAME (Li, Bolkart, Black, Li, Romero, "Learning a model of facial shape and expression from 4D scans",
SIGGRAPH Asia 2017; https://flame.is.tue.mpg.de): a mesh of 5023 vertices and 9976 triangles (checked on the
FLAME 2020 template files named below). Its 68 landmarks are published as an *embedding*: for
each landmark a triangle of FLAME's face list and barycentric weights in it. Nothing here is read from those
files at run time (they are pickles; the project never unpickles input data). The numbers below were derived
once, offline, and are plain integers:

- **Landmark definition** (which triangle, which weights): DECA's ``data/landmark_embedding.npy``
  (https://github.com/yfeng95/DECA, unchanged since its first commit bde12c9; the same file, byte for byte (git
  blob 40fe5090), is MICA's ``data/FLAME2020/landmark_embedding.npy``, github.com/Zielon/MICA, and its first 68
  entries are those of VHAP's ``asset/flame/landmark_embedding_with_eyes.npy``, github.com/ShenhanQian/VHAP),
  keys ``full_lmk_faces_idx`` / ``full_lmk_bary_coords``: the 68 3D landmarks that DECA
  (``decalib/models/FLAME.py``, ``landmarks3d``) and MICA compute on FLAME meshes. An older, independently published
  embedding, TF_FLAME's ``data/flame_static_embedding_68.pkl`` (https://github.com/TimoBolkart/TF_FLAME,
  commit d4dab55), has the *same* triangles and weights for landmarks 31-67 (nose base, eyes, lips: 37 of the
  68); it differs on the jaw contour 0-16, the brows 17-26 and the nose bridge 27-30 (points 0.5-13 mm apart on
  FLAME's template): FLAME has two brow / bridge definitions, and this preset follows DECA's.
- **Triangles' corners**: FLAME's face list as published with its template (TF_FLAME ``data/template.ply``;
  identical in DECA ``data/head_template.obj``, MICA ``data/FLAME2020/head_template.obj`` and VHAP
  ``asset/flame/head_template_mesh.obj``). Only the 68 landmark triangles are kept here
  (:data:`FLAME_LANDMARK_TRIANGLES`, 67 distinct), as the topology fingerprint; the rest of the face list and
  every vertex position stay out of this repository.
- **Vertex ids** (:data:`FLAME_LANDMARKS68`): each landmark's triangle corner nearest to its barycentric point
  on FLAME's template (TF_FLAME ``data/template.ply``, equal to MICA's template to 0.001 mm), the rule
  docs/scan_format.md gives for ``landmarks68`` beside ``landmarks68_surface``. Snapping moves the points by
  1.18 mm mean / 4.66 mm max over the inner landmarks 17-67 (max at 17, the brow's outer end) and 3.36 mm mean /
  7.29 mm max over the jaw contour 0-16, on the template.
- **Jaw contour 0-16**: FLAME's fitting code uses a pose-dependent contour for 2D landmarks (DECA's
  ``dynamic_lmk_faces_idx``: 79 yaw bins of 17 triangles, chosen by the head's yaw, that follow the silhouette;
  at zero yaw it shares 6 of its 17 triangles with the 3D contour). The preset writes the static,
  pose-independent contour of ``full_lmk_faces_idx`` (DECA's 3D landmarks 0-16, the jaw line on the surface),
  like every ``landmarks68`` entry a point of the mesh, not one view's silhouette.

Licences: the landmark numbers come from MPI's FLAME releases (the FLAME model: "Creative Commons Attribution
license", TF_FLAME README, https://flame.is.tue.mpg.de/modellicense.html; DECA / MICA code: non-commercial
research licences; VHAP: CC BY-NC-SA 4.0). Only the 68 ids, 68 triangle indices and their 68 corner triples are
kept here, as facts about the topology; no model file (shape space, template positions, full face list) is.
"""

from __future__ import annotations

import numpy as np

FLAME_VERTEX_COUNT = 5023
FLAME_TRIANGLE_COUNT = 9976
FLAME_CITATION = (
    "FLAME (flame.is.tue.mpg.de) 68 landmarks of github.com/yfeng95/DECA data/landmark_embedding.npy "
    "(full_lmk_*), nearest corners on FLAME's template (github.com/TimoBolkart/TF_FLAME data/template.ply)"
)

# One row per iBUG-68 landmark, in iBUG order (docs/scan_format.md): (its vertex id, 0-based into FLAME's vertex
# list, i.e. an OBJ's `v` lines; the index of its triangle in FLAME's face list, `full_lmk_faces_idx`; that
# triangle's corners as the face list orders them). Landmarks 54 and 64, the outer and inner mouth corner,
# share triangle 917.
_FLAME_TABLE: tuple[tuple[int, int, tuple[int, int, int]], ...] = (
    # jaw contour 0-16 (the subject's right first)
    (2210, 1504, (2210, 2212, 2213)),
    (1935, 7283, (1935, 2705, 1963)),
    (868, 8026, (868, 3183, 3056)),
    (3424, 8391, (3383, 3382, 3424)),
    (3385, 3328, (3385, 3423, 3422)),
    (3389, 8388, (3389, 3387, 3421)),
    (3419, 8386, (3392, 3418, 3419)),
    (3415, 8384, (3415, 3395, 3393)),
    (3414, 8243, (3630, 3414, 3442)),
    (3634, 3112, (3634, 3595, 3598)),
    (3643, 8144, (3643, 3637, 3594)),
    (3587, 8138, (3646, 3583, 3587)),
    (3581, 3081, (3650, 3581, 3649)),
    (3652, 8140, (3652, 3578, 3579)),
    (184, 6536, (2004, 2175, 184)),
    (560, 7028, (568, 1569, 560)),
    (728, 6208, (728, 731, 730)),
    # brows 17-26
    (1984, 6365, (1983, 1984, 1985)),
    (3157, 3772, (3157, 3708, 3158)),
    (335, 2857, (338, 3153, 335)),
    (3705, 8839, (3154, 3712, 3705)),
    (3684, 8777, (2179, 2178, 3684)),
    (3851, 3822, (674, 3851, 673)),
    (3863, 8905, (3863, 3868, 2135)),
    (16, 2262, (2134, 27, 16)),
    (2138, 8891, (2138, 2139, 3865)),
    (571, 5249, (572, 571, 570)),
    # nose 27-35
    (3553, 8626, (2194, 3553, 3542)),
    (3561, 1180, (3561, 739, 3518)),
    (3501, 3742, (1757, 3521, 3501)),
    (3526, 8800, (3526, 3564, 1819)),
    (2748, 2238, (2748, 2746, 2750)),
    (2792, 7341, (2792, 2794, 2795)),
    (3556, 8803, (1692, 3556, 3507)),
    (1675, 5920, (1678, 1677, 1675)),
    (1612, 6229, (1612, 1618, 1610)),
    # eyes 36-47
    (2437, 6768, (2440, 2428, 2437)),
    (2383, 7532, (2383, 2453, 2495)),
    (2494, 3729, (2493, 3689, 2494)),
    (3632, 8731, (2509, 3631, 3632)),
    (2293, 1582, (2293, 2298, 2299)),
    (2296, 8542, (2333, 2296, 2295)),
    (3833, 6409, (3833, 3832, 1358)),
    (1343, 8231, (1342, 1343, 3855)),
    (1034, 6080, (1344, 1218, 1034)),
    (1175, 268, (1182, 1175, 1154)),
    (884, 3695, (955, 883, 884)),
    (881, 5739, (881, 897, 896)),
    # outer lips 48-59
    (2715, 7423, (2845, 2715, 2714)),
    (2813, 7390, (2849, 2813, 2850)),
    (2774, 2354, (2811, 2866, 2774)),
    (3543, 8768, (1657, 3543, 3546)),
    (1657, 5997, (1694, 1657, 1751)),
    (1696, 885, (1734, 1735, 1696)),
    (1579, 917, (1730, 1578, 1579)),
    (1795, 6026, (1774, 1795, 1796)),
    (1865, 6069, (1802, 1865, 1866)),
    (3503, 8799, (1850, 3506, 3503)),
    (2948, 2452, (2905, 2949, 2948)),
    (2898, 7446, (2899, 2898, 2881)),
    # inner lips 60-67
    (2845, 7418, (2719, 2718, 2845)),
    (2785, 3575, (3533, 2786, 2785)),
    (3533, 8635, (3533, 3531, 2786)),
    (1668, 509, (1669, 3533, 1668)),
    (1730, 917, (1730, 1578, 1579)),
    (1848, 6052, (1826, 1848, 1849)),
    (3509, 8668, (3504, 3509, 2937)),
    (2937, 7493, (2938, 2937, 2928)),
)

FLAME_LANDMARKS68: tuple[int, ...] = tuple(row[0] for row in _FLAME_TABLE)
FLAME_LANDMARK_FACE_IDS: tuple[int, ...] = tuple(row[1] for row in _FLAME_TABLE)
# the topology fingerprint: FLAME's landmark triangles
FLAME_LANDMARK_TRIANGLES: tuple[tuple[int, int, int], ...] = tuple(row[2] for row in _FLAME_TABLE)


def flame_topology_problem(faces_v: np.ndarray, n_vertices: int) -> str | None:
    """None when a mesh has FLAME's topology, else the reason. ``faces_v`` (F, 3): its triangles as indices into
    its ``v`` list (an OBJ's, before any seam split), ``n_vertices`` the length of that list.

    FLAME's topology: each of the 67 distinct landmark triangles of :data:`FLAME_LANDMARK_TRIANGLES` is among the
    mesh's triangles (corners in any order, triangles in any order: exporters that re-sort faces keep the mesh).
    The counts are not checked (the preset's vertex count is any above the largest id): FLAME's full template
    has 5023 vertices and 9976 triangles, and variants that keep its vertex ids, DECA's ``head_template`` without
    the eyeballs (3931 vertices, 7800 triangles) or one with teeth appended, hold the same 67 triangles. A mesh
    with other vertex numbering almost never does. ``n_vertices`` is not needed (kept for the preset's
    ``topology_check`` signature).
    """
    f = np.asarray(faces_v, np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        return f"no (F, 3) triangle list (shape {f.shape})"
    # only triangles within FLAME's ids can be landmark triangles: keyed base 5023, the key stays below 2^37 (a
    # base of the mesh's vertex count overflowed int64 above ~2.1 M vertices, and a wrapped key could match)
    n = np.int64(FLAME_VERTEX_COUNT)
    key = lambda t: (t[:, 0] * n + t[:, 1]) * n + t[:, 2]  # noqa: E731  (sorted corners -> one int64)
    have = key(np.sort(f[np.all((f >= 0) & (f < n), axis=1)], axis=1))
    want = np.unique(key(np.sort(np.asarray(FLAME_LANDMARK_TRIANGLES, np.int64), axis=1)))
    missing = int(np.count_nonzero(~np.isin(want, have)))
    if missing:
        return f"{missing} of FLAME's {want.size} landmark triangles missing from the face list"
    return None
