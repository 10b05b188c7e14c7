"""The ICT-FaceKit topology preset's data: Multi-PIE 68 vertex ids and a topology fingerprint (issue 19).

ICT-FaceKit (USC Institute for Creative Technologies, https://github.com/ICT-VGL/ICT-FaceKit, MIT; checked at
commit da5f95a): the ICT Face Model's mesh ``FaceXModel/generic_neutral_mesh.obj`` has 26719 vertices and 26384
polygons (25836 quads, 548 triangles). Its README's "Face Model Topology" and "Face Area Details" tables give
two cut-down variants that keep the leading vertex and polygon order: the full face area (vertices [0:9408],
polygons [0:9229]: 9409 and 9230) and the narrow face area ([0:6705], [0:6559]: 6706 and 6560). All 158
OBJs of the kit's ``FaceXModel/`` (neutral, expressions, identities) have 26719 vertices and carry this
preset's fingerprint (checked offline).

- **Landmark ids** (:data:`ICT_LANDMARKS68`): the README's "Facial Landmarks" list, "Multi-PIE 68 point
  facial landmarks indices", 0-based into the OBJ's ``v`` list, verbatim. (The README's alternative jawlines,
  which "substitute 0-7 / 9-16 in Multi PIE", are not used: the preset keeps the Multi-PIE contour.)
- **Fingerprint** (:data:`ICT_LANDMARK_QUADS`): for each landmark, the polygons of ``generic_neutral_mesh.obj``
  that have it as a corner, with their corners (``v`` ids) in the file's order. Every landmark is an interior
  vertex of four quads: 68 x 4 = 272 distinct quads, polygon indices 0-6401, corner ids 0-6547, so all of them
  are in the narrow face area too. Derived once, offline, from the OBJ at the commit above (its ``f`` lines
  incident on the 68 ids). No vertex position, texture coordinate, shape vector or other part of the face list
  is kept here.

Licence: ICT-FaceKit is released under the MIT License. The 68 ids and 272 quads are facts about the topology
(1156 small integers of a file of ~2.5 MB), cited here with its copyright and permission notice, verbatim
from https://github.com/ICT-VGL/ICT-FaceKit/blob/master/LICENSE (commit da5f95a):

    MIT License

    Copyright (c) 2020 USC Institute for Creative Technologies

    Permission is hereby granted, free of charge, to any person obtaining a copy
    of this software and associated documentation files (the "Software"), to deal
    in the Software without restriction, including without limitation the rights
    to use, copy, modify, merge, publish, distribute, sublicense, and/or sell
    copies of the Software, and to permit persons to whom the Software is
    furnished to do so, subject to the following conditions:

    The above copyright notice and this permission notice shall be included in all
    copies or substantial portions of the Software.

    THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR
    IMPLIED, INCLUDING BUT NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY,
    FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO EVENT SHALL THE
    AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER
    LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM,
    OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER DEALINGS IN THE
    SOFTWARE.
"""

from __future__ import annotations

import numpy as np

ICT_VERTEX_COUNTS = {"full": 26719, "face area": 9409, "narrow face area": 6706}  # the README's variants
ICT_POLYGON_COUNTS = {"full": 26384, "face area": 9230, "narrow face area": 6560}
ICT_CITATION = (
    "ICT-FaceKit (github.com/ICT-VGL/ICT-FaceKit, MIT) README, Facial Landmarks (Multi-PIE 68); fingerprint: "
    "the quads around them in FaceXModel/generic_neutral_mesh.obj"
)

# One row per Multi-PIE / iBUG-68 landmark, in iBUG order (docs/scan_format.md): (its vertex id, 0-based into the
# OBJ's `v` list; the four quads of generic_neutral_mesh.obj around it, corners in the file's cyclic order).
_ICT_TABLE: tuple[tuple[int, tuple[tuple[int, int, int, int], ...]], ...] = (
    (1225, ((1641, 1225, 1795, 1794), (1796, 1795, 1225, 1227), (1225, 1882, 1881, 1227), (1883, 1882, 1225, 1641))),
    (1888, ((1047, 1197, 1888, 1889), (1197, 254, 1887, 1888), (1888, 1887, 1237, 1238), (1889, 1888, 1238, 1239))),
    (1052, ((1054, 1217, 1220, 1052), (1052, 1220, 1892, 1893), (442, 1054, 1052, 443), (1893, 1894, 443, 1052))),
    (367, ((365, 364, 366, 367), (367, 366, 373, 372), (367, 372, 371, 368), (365, 367, 368, 369))),
    (1719, ((1719, 1720, 759, 748), (1458, 1718, 1719, 748), (1719, 1718, 1457, 747), (758, 1720, 1719, 747))),
    (1722, ((1722, 1723, 1673, 1672), (1721, 1722, 1672, 1671), (1722, 1721, 765, 781), (1723, 1722, 781, 786))),
    (2199, ((242, 803, 2199, 2200), (803, 810, 2198, 2199), (2199, 2198, 809, 804), (2200, 2199, 804, 250))),
    (1447, ((1441, 1442, 1447, 1448), (1442, 1443, 1446, 1447), (1447, 1446, 1496, 1497), (1448, 1447, 1497, 1498))),
    (966, ((877, 965, 966, 878), (878, 966, 962, 879), (3118, 3119, 966, 965), (3119, 3120, 962, 966))),
    (3661, ((3655, 3662, 3661, 3656), (3656, 3661, 3660, 3657), (3661, 3711, 3710, 3660), (3662, 3712, 3711, 3661))),
    (4390, ((3044, 2483, 4391, 4390), (3051, 3044, 4390, 4389), (4390, 3045, 3050, 4389), (4391, 2491, 3045, 4390))),
    (3927, ((3927, 3879, 3880, 3928), (3926, 3878, 3879, 3927), (3927, 3022, 3006, 3926), (3928, 3027, 3022, 3927))),
    (3924, ((3924, 2989, 3000, 3925), (3672, 2989, 3924, 3923), (3924, 2988, 3671, 3923), (2999, 2988, 3924, 3925))),
    (2608, ((2606, 2608, 2607, 2605), (2608, 2613, 2614, 2607), (2608, 2609, 2612, 2613), (2606, 2610, 2609, 2608))),
    (3272, ((3274, 3272, 3438, 3435), (3272, 4093, 4092, 3438), (2683, 2684, 3272, 3274), (4093, 3272, 2684, 4094))),
    (4088, ((3267, 4089, 4088, 3415), (3415, 4088, 4087, 2495), (4088, 3456, 3455, 4087), (4089, 3457, 3456, 4088))),
    (3443, ((3850, 3997, 3998, 3443), (3999, 3445, 3443, 3998), (3443, 3445, 4081, 4082), (4083, 3850, 3443, 4082))),
    (268, ((269, 268, 267, 270), (994, 995, 268, 269), (268, 432, 431, 267), (432, 268, 995, 996))),
    (493, ((295, 493, 494, 296), (492, 493, 295, 436), (1007, 1008, 493, 492), (494, 493, 1008, 1009))),
    (1914, ((1914, 1915, 301, 309), (1913, 1914, 309, 439), (1029, 1030, 1914, 1913), (1030, 1031, 1915, 1914))),
    (2044, ((2043, 2041, 2042, 2044), (2044, 2042, 2035, 2038), (2048, 2043, 2044, 2057), (2057, 2044, 2038, 2056))),
    (1401, ((2007, 1401, 1402, 2006), (1616, 1401, 2007, 2008), (1401, 2055, 2050, 1402), (1616, 2054, 2055, 1401))),
    (3615, ((3615, 4207, 4206, 3616), (3825, 4208, 4207, 3615), (4250, 3615, 3616, 4246), (3825, 3615, 4250, 4249))),
    (4240, ((4238, 4237, 4239, 4240), (4231, 4238, 4240, 4234), (4252, 4240, 4239, 4244), (4234, 4240, 4252, 4251))),
    (4114, ((4114, 2550, 2542, 4115), (4113, 2680, 2550, 4114), (3249, 4113, 4114, 3250), (3250, 4114, 4115, 3251))),
    (2734, ((2536, 2537, 2735, 2734), (2733, 2677, 2536, 2734), (3227, 2733, 2734, 3228), (2735, 3229, 3228, 2734))),
    (2509, ((2510, 2511, 2508, 2509), (3214, 2510, 2509, 3215), (2509, 2508, 2672, 2673), (2673, 3216, 3215, 2509))),
    (978, ((978, 1387, 1388, 971), (977, 1386, 1387, 978), (3602, 978, 971, 3603), (977, 978, 3602, 3601))),
    (4527, ((4526, 4527, 4522, 4521), (4527, 4528, 4523, 4522), (1347, 1348, 4527, 4526), (1348, 3564, 4528, 4527))),
    (4942, ((4941, 4624, 4840, 4942), (4947, 4941, 4942, 4948), (5398, 4942, 4840, 5089), (5403, 4948, 4942, 5398))),
    (4857, ((4728, 4841, 4857, 4858), (4857, 4838, 4587, 4858), (5193, 5316, 4857, 4841), (4857, 5316, 5052, 4838))),
    (1140, ((68, 1267, 1268, 1140), (69, 68, 1140, 1141), (1268, 1269, 1171, 1140), (1141, 1140, 1171, 1172))),
    (2075, ((2075, 2074, 1175, 1144), (108, 2076, 2075, 1144), (2075, 2087, 2086, 2074), (2088, 2087, 2075, 2076))),
    (1147, ((129, 1146, 1147, 5), (1146, 1177, 1178, 1147), (2370, 5, 1147, 3366), (3366, 1147, 1178, 3396))),
    (4269, ((4269, 3364, 3394, 4268), (2349, 3364, 4269, 4270), (4269, 4268, 4280, 4281), (4282, 4270, 4269, 4281))),
    (3360, ((2309, 3360, 3486, 3485), (2310, 3361, 3360, 2309), (3486, 3360, 3390, 3487), (3361, 3391, 3390, 3360))),
    (1507, ((1546, 1507, 1547, 1581), (569, 570, 1507, 1546), (2243, 2242, 1547, 1507), (2244, 2243, 1507, 570))),
    (1542, ((1541, 1542, 1577, 1576), (1578, 1577, 1542, 1543), (1023, 1542, 1541, 691), (1542, 1023, 605, 1543))),
    (1537, ((1536, 1537, 1573, 1572), (1930, 1931, 1573, 1537), (617, 1537, 1536, 616), (1537, 617, 1929, 1930))),
    (1528, ((1529, 625, 621, 1528), (1529, 1528, 620, 626), (1528, 2234, 2233, 620), (2235, 2234, 1528, 621))),
    (1518, ((1517, 1518, 1558, 1557), (1518, 1519, 1559, 1558), (592, 591, 1518, 1517), (1519, 1518, 591, 590))),
    (1511, ((1510, 1511, 1551, 1550), (1552, 1551, 1511, 1512), (860, 1511, 1510, 587), (1511, 860, 581, 1512))),
    (3742, ((3743, 3742, 2862, 2866), (3743, 2867, 2861, 3742), (3742, 2861, 4424, 4425), (4426, 2862, 3742, 4425))),
    (3751, ((3750, 3786, 3787, 3751), (4130, 3751, 3787, 4131), (2858, 2857, 3750, 3751), (3751, 4130, 4129, 2858))),
    (3756, ((3755, 3790, 3791, 3756), (3792, 3757, 3756, 3791), (3243, 2932, 3755, 3756), (3756, 3757, 2846, 3243))),
    (3721, ((3760, 3795, 3761, 3721), (2810, 3760, 3721, 2811), (4434, 3721, 3761, 4433), (4435, 2811, 3721, 4434))),
    (3725, ((3724, 3764, 3765, 3725), (3766, 3726, 3725, 3765), (3101, 2828, 3724, 3725), (3725, 3726, 2822, 3101))),
    (3732, ((3731, 3771, 3772, 3732), (3732, 3772, 3773, 3733), (2833, 3731, 3732, 2832), (3733, 2831, 2832, 3732))),
    (5708, ((5680, 5651, 5681, 5708), (5680, 5708, 5733, 5706), (5681, 5926, 5927, 5708), (5708, 5927, 5929, 5733))),
    (5695, ((5634, 5662, 5695, 5665), (5662, 5692, 5720, 5695), (5695, 143, 138, 5665), (147, 143, 5695, 5720))),
    (2081, ((161, 154, 2081, 2082), (2082, 2081, 2069, 2070), (6043, 2081, 154, 5784), (2081, 6043, 6029, 2069))),
    (0, ((400, 171, 0, 2), (2641, 2, 0, 2412), (171, 5829, 5525, 0), (2412, 0, 5525, 6334))),
    (4275, ((2402, 4276, 4275, 2395), (4276, 4264, 4263, 4275), (6547, 6289, 2395, 4275), (4275, 4263, 6533, 6547))),
    (6200, ((6139, 6170, 6200, 6167), (6167, 6200, 6225, 6197), (6200, 6170, 2379, 2384), (2388, 6225, 6200, 2384))),
    (6213, ((6185, 6213, 6186, 6156), (6185, 6211, 6238, 6213), (6186, 6213, 6432, 6431), (6213, 6238, 6434, 6432))),
    (6346, ((6330, 6346, 6331, 6312), (6345, 6357, 6346, 6330), (6346, 6358, 6347, 6331), (6357, 6367, 6358, 6346))),
    (6461, ((6461, 6460, 6481, 6480), (6462, 6461, 6480, 6479), (6461, 6475, 6474, 6460), (6462, 6476, 6475, 6461))),
    (5518, ((5934, 5933, 5518, 5945), (5933, 5932, 5520, 5518), (6439, 5945, 5518, 6438), (6438, 5518, 5520, 6437))),
    (5957, ((5957, 5976, 5977, 5956), (5958, 5975, 5976, 5957), (5957, 5956, 5970, 5971), (5958, 5957, 5971, 5972))),
    (5841, ((5825, 5807, 5826, 5841), (5840, 5825, 5841, 5852), (5841, 5826, 5842, 5853), (5852, 5841, 5853, 5862))),
    (5702, ((5674, 5647, 5675, 5702), (5700, 5674, 5702, 5727), (5676, 5703, 5702, 5675), (5703, 5730, 5727, 5702))),
    (5711, ((5684, 5683, 5711, 5712), (5712, 5711, 5738, 5739), (5656, 5687, 5738, 5711), (5626, 5656, 5711, 5683))),
    (5533, ((5526, 5779, 5796, 5533), (5532, 5533, 5796, 5810), (5526, 5533, 6301, 6284), (5532, 6315, 6301, 5533))),
    (6216, ((6189, 6217, 6216, 6188), (6217, 6244, 6243, 6216), (6161, 6216, 6243, 6192), (6131, 6188, 6216, 6161))),
    (6207, ((6179, 6207, 6180, 6152), (6205, 6232, 6207, 6179), (6181, 6180, 6207, 6208), (6208, 6207, 6232, 6235))),
    (6470, ((6470, 6471, 6365, 6372), (6379, 6469, 6470, 6372), (6456, 6470, 6469, 6455), (6457, 6471, 6470, 6456))),
    (5517, ((5938, 5937, 5515, 5517), (5517, 5519, 5939, 5938), (6443, 5517, 5515, 6442), (5517, 6443, 6444, 5519))),
    (5966, ((5966, 5867, 5860, 5967), (5874, 5867, 5966, 5965), (5952, 5951, 5965, 5966), (5953, 5952, 5966, 5967))),
)  # fmt: skip

ICT_LANDMARKS68: tuple[int, ...] = tuple(row[0] for row in _ICT_TABLE)
# the topology fingerprint: the quads around the landmarks (272: no two landmarks share a quad)
ICT_LANDMARK_QUADS: tuple[tuple[int, int, int, int], ...] = tuple(
    dict.fromkeys(quad for row in _ICT_TABLE for quad in row[1])
)


def _sorted_keys(tris: np.ndarray, base: np.int64) -> np.ndarray:
    """(T, 3) corner ids below ``base`` -> one int64 per triangle, its corners as a set (sorted)."""
    s = np.sort(tris, axis=1)
    return (s[:, 0] * base + s[:, 1]) * base + s[:, 2]


def ict_topology_problem(faces_v: np.ndarray, n_vertices: int) -> str | None:
    """None when a mesh has ICT-FaceKit's topology, else the reason. ``faces_v`` (F, 3): its triangles as indices
    into its ``v`` list (an OBJ's, before any seam split), ``n_vertices`` the length of that list.

    ICT-FaceKit's topology: each of the 272 quads of :data:`ICT_LANDMARK_QUADS` (a, b, c, d) is among the mesh's
    triangles as one of its two triangulations, {a, b, c} + {a, c, d} or {a, b, d} + {b, c, d} (the OBJ reader's
    fan, or an exporter's choice of diagonal), triangles in any order, corners in any order. The counts are not
    checked: the full model (26719 vertices), its face area (9409) and narrow face area (6706), and any of
    them with parts appended (more vertices and triangles after ICT's) hold the same quads; a mesh with other
    vertex numbering almost never does. A quad split otherwise (e.g. at an added centre vertex) does not match.
    ``n_vertices`` is not needed (kept for the preset's ``topology_check`` signature).
    """
    f = np.asarray(faces_v, np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        return f"no (F, 3) triangle list (shape {f.shape})"
    q = np.asarray(ICT_LANDMARK_QUADS, np.int64)
    base = np.int64(int(q.max()) + 1)  # only triangles among the fingerprint's ids can match; keys < 2^39
    have = _sorted_keys(f[np.all((f >= 0) & (f < base), axis=1)], base)
    a, b, c, d = q.T
    present = lambda *corners: np.isin(_sorted_keys(np.stack(corners, 1), base), have)  # noqa: E731
    ok = (present(a, b, c) & present(a, c, d)) | (present(a, b, d) & present(b, c, d))
    missing = int(np.count_nonzero(~ok))
    if missing:
        return f"{missing} of ICT-FaceKit's {len(q)} landmark quads missing from the face list"
    return None
