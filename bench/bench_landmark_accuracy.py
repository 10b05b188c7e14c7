"""Accuracy of the landmarks found from a scan's renders (datagen.scan_landmarks), per landmark group, with and
without the refinement on the render (datagen.landmark_refine) and on the geometry (refine_nose,
refine_lower_nose), and the per-landmark 2D bias of the detections in the frontal fine view.

Procedural heads (renderers.synth_scan), landmarks withheld. Reference: the heads' designed landmarks on their
triangles, not snapped to vertices (``landmarks68_surface``, = ``Scan.landmarks68_m``). The fine views are
rendered and detected once per head; "raw" combines the detections as they are, "colour" after
``refine_views`` only, "refined" also after ``refine_nose`` and ``refine_lower_nose`` (what ``find_landmarks``
does by default); a summary of the inner landmarks per seed (refined, on the surface) closes the output. Each is reported two ways:
"surface", the combined points put on the mesh (``snap_to_surface``, what scan.json ``landmarks68_surface``
now stores) against the designed points, and "vertex", the nearest vertex (``snap_to_vertices``, all that
``landmarks68`` alone could store) against the designed points' own vertices (the snapped-vs-snapped figure of
the format before ``landmarks68_surface``). Also printed: the FFHQ crop shift at 512² (as
tests/test_scan_import_landmarks.py measures it) for both, what vertex ids alone cost the designed landmarks,
and the surface shift with the eyes' or the mouth corners' points replaced by the truth (which feature the
remaining shift comes from). Prints figures; no assertion.
Run: .venv/bin/python bench/bench_landmark_accuracy.py [--seeds 0 1] [--bias]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from datagen import scan_landmarks as sl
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--texture", type=int, default=512, help="texture size of the heads")
    ap.add_argument("--bias", action="store_true", help="print the per-landmark 2D bias table (frontal view)")
    args = ap.parse_args()
    det = get_detector("mediapipe")
    opt = sl.LandmarkOptions()
    summary = []
    for seed in args.seeds:
        head = synth_head(seed, texture_size_px=args.texture)
        scan = without_landmarks(head)
        designed_vertices = head.vertices_m[landmark_vertex_ids(head)]
        plain = sl.find_landmarks(scan, dataclasses.replace(opt, refine=False), det)  # renders + raw detections
        views, raw = list(plain.views), list(plain.detections)
        refined = sl.refine_views(views, raw)
        print(f"seed {seed} (texture {args.texture}²):")
        for label, dets, nose in (("raw", raw, False), ("colour", refined, False), ("refined", refined, True)):
            comb, _, _ = sl.combine_views(scan, views, dets)
            if nose:
                comb = sl.refine_lower_nose(scan, sl.refine_nose(scan, comb))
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
        summary.append((seed, e))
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
    for seed, e in summary:
        worst = 17 + np.argsort(e[17:])[::-1][:3]
        print(
            f"  seed {seed}: mean {e[17:].mean():.2f} mm, max {e[17:].max():.2f} mm (worst "
            + ", ".join(f"{i}: {e[i]:.1f}" for i in worst)
            + ")"
        )


if __name__ == "__main__":
    main()
