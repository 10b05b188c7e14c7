"""Accuracy of the landmarks found from a scan's renders (datagen.scan_landmarks), per landmark group, with and
without the refinement on the render (datagen.landmark_refine) and on the geometry (refine_nose,
refine_lower_nose), and the per-landmark 2D bias of the detections in the frontal fine view.

Procedural heads (renderers.synth_scan), landmarks withheld. Reference: the heads' designed landmarks on their
triangles, not snapped to vertices (``landmarks68_surface``, = ``Scan.landmarks68_m``). The fine views are rendered
and detected once per head; "raw" combines the detections as they are, "colour" after ``refine_views`` only,
"refined" also after ``refine_geometry`` (``refine_eyelids``, ``refine_nose``, ``refine_lower_nose``: what
``find_landmarks`` does by default); a summary of the inner landmarks per seed (refined, on the surface; with their median cross-view spread and
what the reliability rule, ``datagen.scan_landmarks.reliability_problem``, makes of it) closes the output. Each is reported two ways: "surface", the combined points put on the mesh (``snap_to_surface``, what
scan.json ``landmarks68_surface`` now stores) against the designed points, and "vertex", the nearest vertex
(``snap_to_vertices``, all that ``landmarks68`` alone could store) against the designed points' own vertices (the
snapped-vs-snapped figure of the format before ``landmarks68_surface``). Also printed: the FFHQ crop shift at 512²
(as tests/test_scan_import_landmarks.py measures it) for both, what vertex ids alone cost the designed landmarks,
and the surface shift with the eyes' or the mouth corners' points replaced by the truth (which feature the remaining
shift comes from), with the 3D errors of the points the crop uses (the eye means, 48 and 54). With ``--tilt DEG``
the heads are posed in the scan's frame instead (untilted, then pitched, turned and rolled by ±DEG,
``datagen.head_pose.rotation_xyz`` about the origin; truth posed alike) and ``find_landmarks`` runs as it is
("after") and without its second pass in the face's frame (``repose_deg`` inf, "before"); each case prints both and
the pose the first pass estimated. With ``--orientation`` each posed head is also turned into a user form's axes (Z
up, face toward -Y) and only ``find_orientation`` (what ``datagen scan import`` runs) is checked: it must give the
axis turn back. With ``--geometry`` the heads are geometry-only (diffuse replaced by grey 0.5: "colour" is then
``refine_views_on_geometry`` and "refined" adds ``refine_geometry(..., features=True)``), with ``--relief features``
built with the features in their geometry (``synth_head(relief="features")``). Prints figures; no assertion. Run:
.venv/bin/python bench/bench_landmark_accuracy.py [--seeds 0 1] [--bias] [--texture 256 512] [--tilt 10
[--orientation]] [--geometry] [--relief features] (several textures: every seed at each, one run)
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from datagen import scan_landmarks as sl
from datagen.head_pose import rotation_xyz
from datagen.landmarks import get_detector
from renderers.camera import project_points
from renderers.scan import landmark_vertex_ids, without_landmarks
from renderers.synth_scan import synth_head

GROUPS = {
    "brows 17-26": range(17, 27),
    "bridge 27-30": range(27, 31),
    "lower nose 31-35": range(31, 36),
    "eyes 36-47": range(36, 48),
    "outer lip 48-59": range(48, 60),
    "inner lip 60-67": range(60, 68),
}
CROP_VIEWS = ((0.0, 0.0), (0.0, -38.18), (0.0, 38.18), (-23.33, -16.36), (23.33, 16.36), (11.67, -60.0))


def crop_shift_px(head, points_m: np.ndarray, reference_m: np.ndarray | None = None) -> np.ndarray:
    """Largest FFHQ-crop corner displacement at 512² of ``points_m`` against ``reference_m`` (default the head's
    landmarks), per view."""
    from datagen.align import compute_alignment, corner_displacement_px
    from datagen.pairs.sources.scan import raw_camera

    out = []
    for pitch, yaw in CROP_VIEWS:
        cam = raw_camera(head, 512, pitch, yaw)

        def crop(p: np.ndarray, cam=cam):
            lm, _ = project_points(cam.K_array, cam.world_to_camera_array, p)
            return compute_alignment(lm, (512, 512), 512)

        ref = head.landmarks68_m if reference_m is None else reference_m
        out.append(corner_displacement_px(crop(ref), crop(points_m)))
    return np.array(out)


def report(label: str, head, positions_m: np.ndarray, reference_m: np.ndarray) -> np.ndarray:
    """Print the errors of ``positions_m`` (68, 3) against ``reference_m``; returns them (mm)."""
    e = np.linalg.norm(positions_m - reference_m, axis=1) * 1000.0
    worst = 17 + np.argsort(e[17:])[::-1][:3]
    shift = crop_shift_px(head, positions_m, reference_m)
    print(
        f"  {label:16s} inner 17-67 mean {e[17:].mean():.2f} mm max {e[17:].max():.2f} mm (worst "
        + ", ".join(f"{i}: {e[i]:.1f}" for i in worst)
        + f"); jaw 0-16 mean {e[:17].mean():.2f} mm; "
        f"FFHQ crop 512² shift mean {shift.mean():.2f} px max {shift.max():.2f} px"
    )
    print(
        "                   "
        + "; ".join(f"{g} {e[list(r)].mean():.2f}/{e[list(r)].max():.1f}" for g, r in GROUPS.items())
        + "  (mean/max mm)"
    )
    return e


USER_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # ours -> Z up, face toward -Y


def tilt_cases(deg: float) -> list[tuple[str, tuple[float, float, float]]]:
    """(label, (pitch, yaw, roll) degrees): untilted, then +-``deg`` about x, y and z."""
    out = [("0", (0.0, 0.0, 0.0))]
    for k, name in enumerate(("pitch", "yaw", "roll")):
        for sign in (1.0, -1.0):
            a = [0.0, 0.0, 0.0]
            a[k] = sign * deg
            out.append((f"{name} {sign * deg:+g}", (a[0], a[1], a[2])))
    return out


def _attempt(scan, opt: sl.LandmarkOptions, det) -> sl.FoundLandmarks | str:
    """``find_landmarks`` or, where it refuses the scan, the refusal's reason."""
    try:
        return sl.find_landmarks(scan, opt, det)
    except sl.NoFaceError as exc:
        return str(exc)


def inner_errors(found: sl.FoundLandmarks, truth_m: np.ndarray) -> np.ndarray:
    return np.linalg.norm(found.positions_m - truth_m, axis=1)[17:] * 1000.0


def run_tilts(seeds: list[int], deg: float, texture: int, orientation: bool) -> None:
    """The ``--tilt`` table: per seed and pose, inner 17-67 mean / max before and after the second pass."""
    det = get_detector("mediapipe")
    opt = sl.LandmarkOptions()
    before_opt = dataclasses.replace(opt, repose_deg=float("inf"))
    rows = []
    for seed in seeds:
        head = synth_head(seed, texture_size_px=texture)
        for label, angles in tilt_cases(deg):
            r = rotation_xyz(*angles)
            posed = sl.rotate_scan(head, r)
            scan = dataclasses.replace(posed, landmarks68_m=None, landmarks68_vertex_ids=None)
            if orientation:
                try:
                    turn = sl.find_orientation(sl.rotate_scan(scan, USER_AXES), opt, det)
                    got = "recovered" if np.array_equal(turn, USER_AXES.T) else f"WRONG {turn.tolist()}"
                except sl.NoFaceError as exc:
                    got = f"refused ({exc})"
                print(f"seed {seed} {label:9s}: find_orientation {got}", flush=True)
                continue
            after = _attempt(scan, opt, det)
            before = (
                after if isinstance(after, sl.FoundLandmarks) and after.passes == 1 else _attempt(scan, before_opt, det)
            )
            errors = {
                k: None if isinstance(v, str) else inner_errors(v, posed.landmarks68_m)
                for k, v in (("before", before), ("after", after))
            }
            cells = [
                f"{k} refused ({v})"
                if isinstance(v, str)
                else f"{k} mean {errors[k].mean():.2f} max "
                f"{errors[k].max():.2f} mm (worst {17 + int(np.argmax(errors[k]))})"
                for k, v in (("before", before), ("after", after))
            ]
            if isinstance(after, sl.FoundLandmarks):
                pose = after.head_pose
                cells.append(f"passes {after.passes}; estimated {pose.describe() if pose else 'none'}")
            print(f"seed {seed} {label:9s}: " + "; ".join(cells), flush=True)
            rows.append((label, errors))
    det.close()
    if orientation:
        return
    print("per pose over the seeds, inner 17-67 (mean of the per-head means; largest max; heads refused):")
    for label, _ in tilt_cases(deg):
        cells = []
        for k in ("before", "after"):
            es = [e[k] for lab, e in rows if lab == label and e[k] is not None]
            refused = sum(e[k] is None for lab, e in rows if lab == label)
            got = f"mean {np.mean([e.mean() for e in es]):.2f} max {max(e.max() for e in es):.2f} mm" if es else "-"
            cells.append(f"{k} {got}" + (f", {refused} refused" if refused else ""))
        print(f"  {label:9s}: " + "; ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument(
        "--texture", type=int, nargs="+", default=[512], help="texture size(s) of the heads (several: each in turn)"
    )
    ap.add_argument("--bias", action="store_true", help="print the per-landmark 2D bias table (frontal view)")
    ap.add_argument(
        "--tilt",
        type=float,
        default=None,
        metavar="DEG",
        help="pose the heads by +-DEG about x, y, z and compare find_landmarks with and without its second pass",
    )
    ap.add_argument(
        "--orientation",
        action="store_true",
        help="with --tilt: check find_orientation on each posed head (in user axes) instead",
    )
    ap.add_argument("--geometry", action="store_true", help="geometry-only heads (grey diffuse, no texture)")
    ap.add_argument("--relief", default="smooth", choices=("smooth", "features"), help="synth_head's relief")
    args = ap.parse_args()
    if args.tilt is not None:
        for texture in args.texture:
            run_tilts(args.seeds, args.tilt, texture, args.orientation)
        return
    det = get_detector("mediapipe")
    opt = sl.LandmarkOptions()
    summary = []
    for texture, seed in ((t, s) for t in args.texture for s in args.seeds):
        head = synth_head(seed, texture_size_px=texture, relief=args.relief)
        scan = without_landmarks(head)
        if args.geometry:
            scan = dataclasses.replace(scan, diffuse_albedo=np.full((16, 16, 3), 0.5, np.float32))
        designed_vertices = head.vertices_m[landmark_vertex_ids(head)]
        # renders + raw detections; the reliability rule is judged below on the refined spread, as find_landmarks does
        plain = sl.find_landmarks(scan, dataclasses.replace(opt, refine=False, reliable_only=False), det)
        views, raw = list(plain.views), list(plain.detections)
        refined = sl.refine_views_on_geometry(scan, views, raw) if args.geometry else sl.refine_views(views, raw)
        print(f"seed {seed} (texture {texture}²):")
        for label, dets, nose in (("raw", raw, False), ("colour", refined, False), ("refined", refined, True)):
            comb, spread, used = sl.combine_views(scan, views, dets)
            if nose:
                comb = sl.refine_geometry(scan, comb, features=args.geometry)
            on_mesh = sl.snap_to_surface(scan, comb).interpolate(scan.vertices_m, scan.faces)
            e = report(f"{label} surface", head, on_mesh, head.landmarks68_m)
            report(f"{label} vertex", head, scan.vertices_m[sl.snap_to_vertices(scan, comb)], designed_vertices)
            if nose:
                parts = []
                for name, idx in (("eyes 36-47", list(range(36, 48))), ("mouth corners 48/54", [48, 54])):
                    fixed = on_mesh.copy()
                    fixed[idx] = head.landmarks68_m[idx]
                    parts.append(f"{name} at the truth {crop_shift_px(head, fixed).mean():.2f} px")
                print("  refined surface crop shift mean with " + ", with ".join(parts))
                err = (on_mesh - head.landmarks68_m) * 1000.0
                crop_points = {
                    "eye mean 36-41": err[36:42].mean(0),
                    "eye mean 42-47": err[42:48].mean(0),
                    "48": err[48],
                    "54": err[54],
                }
                print(
                    "  refined surface errors of the crop's points (x, y, z mm; our frame: x the subject's left, "
                    "y up, z forward): "
                    + "; ".join(f"{k} ({v[0]:+.2f}, {v[1]:+.2f}, {v[2]:+.2f})" for k, v in crop_points.items())
                )
        # as find_landmarks judges it: the outer lip's bound too on a geometry-only head (--geometry)
        problem = sl.reliability_problem(
            dataclasses.replace(plain, spread_mm=spread, views_used=used), geometry_only_scan=sl.geometry_only(scan)
        )
        summary.append((seed, texture, e, crop_shift_px(head, on_mesh), spread, problem))
        floor = crop_shift_px(head, designed_vertices)
        print(
            f"  vertex ids alone: the designed landmarks' vertices vs the designed landmarks: FFHQ crop shift mean "
            f"{floor.mean():.2f} px max {floor.max():.2f} px"
        )
        if args.bias:
            v = views[0]
            xy, z = project_points(v.camera.K_array, v.camera.world_to_camera_array, head.landmarks68_m)
            mm = z / v.camera.K_array[0, 0] * 1000.0
            print("  2D bias in the frontal view (image x right, y down; mm at the landmark), raw -> refined:")
            for g, r in GROUPS.items():
                cells = []
                for i in r:
                    a = (raw[0][i] - xy[i]) * mm[i]
                    b = (refined[0][i] - xy[i]) * mm[i] if np.all(np.isfinite(refined[0][i])) else (np.nan, np.nan)
                    cells.append(f"{i}:({a[0]:+.1f},{a[1]:+.1f})->({b[0]:+.1f},{b[1]:+.1f})")
                print(f"    {g}: " + " ".join(cells))
    det.close()
    print("summary, inner 17-67 as find_landmarks returns them (on the surface, against the designed points):")
    for seed, texture, e, shift, spread, problem in summary:
        worst = 17 + np.argsort(e[17:])[::-1][:3]
        print(
            f"  seed {seed} ({texture}²): mean {e[17:].mean():.2f} mm, max {e[17:].max():.2f} mm (worst "
            + ", ".join(f"{i}: {e[i]:.1f}" for i in worst)
            + f"); FFHQ crop 512² shift mean {shift.mean():.2f} px max {shift.max():.2f} px; inner cross-view spread "
            f"median {np.nanmedian(spread[17:]):.2f} mm (reliability rule: "
            f"{'accepted' if problem is None else 'refused'})"
        )


if __name__ == "__main__":
    main()
