"""``datagen olat synth`` and ``datagen olat relight``."""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

import numpy as np

from manifests.cli_types import int_list, int_range, out_dir, positive_float, positive_int, torch_device

log = logging.getLogger(__name__)

SYNTH_EPILOG = """\
Renders a synthetic OLAT subject with Mitsuba (a textured diffuse sphere plus a smaller shadow-casting
sphere, one directional light of unit irradiance per light of our own 331-light dome) and writes the
FaceOLAT layout: ROOT/CamXX/<id>/<id>.<frame+1:06d>.exr, both light JSON files, the full-lit frames and
ground truth (ROOT/groundtruth/CamXX/<id>/albedo.exr, normal.exr, mask.exr).

example:
  datagen olat synth --out /tmp/olat_synth --cameras 2 --resolution 64
  datagen olat relight --olat /tmp/olat_synth --subject synth0000 --camera Cam00 \\
      --hdri "$(python -c 'from hdri.library import builtin_hdri_dir; print(builtin_hdri_dir())')/studio.exr" \\
      --rotations 4 --out /tmp/olat_relit
"""

RELIGHT_EPILOG = """\
Relit image k = exposure · Σ_i w_ki · OLAT_i (linear), with w_ki the integral of the HDRI radiance over the
cell of light i (exact pixel solid angles, radiance·sr; see docs/olat.md). Writes DIR/relit_XXXX.exr
(linear), DIR/relit_XXXX.png (sRGB), DIR/albedo.exr (diffuse-albedo proxy) and DIR/weights.json (per image:
hdri, env_to_world, exposure, the Nx3 weights).

examples:
  # 8 rotations about +Y, evenly spaced yaw
  datagen olat relight --olat /data/FaceOLAT --subject 001 --camera Cam07 --hdri sunset.exr --rotations 8 --out out/
  # one given rotation, exact parity with the official Voronoi cells
  datagen olat relight --olat /data/FaceOLAT --subject 001 --camera Cam07 --hdri sunset.exr \\
      --env-to-world '[[1,0,0],[0,1,0],[0,0,1]]' --cell-map voronoi_indices.exr --out out/
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("olat", help="OLAT relighting: synthetic subjects, HDRI relighting", description="OLAT relighting.")
    osub = p.add_subparsers(dest="olat_command", metavar="ACTION", required=True)

    s = osub.add_parser("synth", help="render a synthetic OLAT subject (FaceOLAT layout)", epilog=SYNTH_EPILOG,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--out", required=True, type=out_dir, help="ROOT folder to write")
    s.add_argument("--cameras", type=int_range(1, 64), default=3, help="cameras on an arc around +Z, 1-64 (default 3)")
    s.add_argument("--resolution", type=int_range(4, 4096), default=64, help="image width = height, 4-4096 px (default 64)")
    s.add_argument("--seed", type=int_range(0, 2**31 - 1), default=0, help="seed (>= 0) of the textures and the frame order")
    s.add_argument("--spp", type=int_range(1, 1 << 24), default=16, help="samples per pixel of each OLAT render, >= 1 (default 16)")
    s.add_argument("--scan", type=Path, default=None,
                   help="a scan folder (renderers.scan format; e.g. from `datagen scan synth`) rendered diffuse-only "
                        "instead of the built-in spheres")
    s.set_defaults(func=_cmd_synth)

    r = osub.add_parser("relight", help="relight one subject-camera stack under an HDRI", epilog=RELIGHT_EPILOG,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--olat", required=True, type=Path, help="FaceOLAT ROOT (CamXX/<capture id>/...)")
    r.add_argument("--subject", required=True, help="capture id (or a unique prefix of it)")
    r.add_argument("--camera", required=True, help="camera folder, e.g. Cam07")
    r.add_argument("--hdri", required=True, type=Path, help="equirect .exr/.hdr map")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--rotations", type=positive_int, default=None, help="N rotations about +Y, yaw = 360°·k/N (default 1)")
    g.add_argument("--env-to-world", default=None,
                   help="a 3x3 rotation or a list of them, as JSON text or a .json file")
    r.add_argument("--exposure", type=positive_float, default=1.0, help="radiance factor > 0, recorded (default 1)")
    r.add_argument("--out", required=True, type=out_dir, help="output folder")
    r.add_argument("--lights", type=Path, default=None, help="folder with the two light JSON files")
    r.add_argument("--cell-map", type=Path, default=None, help="given cell index map (e.g. voronoi_indices.exr)")
    r.add_argument("--basis", choices=["nearest", "smooth"], default="nearest",
                   help="nearest-direction cells (default) or the smooth barycentric basis")
    r.add_argument("--bad-frames", type=int_list, default=(),
                   help="comma-separated pattern frames (0-based, < frames of the pattern) to skip, e.g. 17,203")
    r.add_argument("--downsample", type=int_range(1, 64), default=1, help="integer box downsampling on read, 1-64 (default 1)")
    r.add_argument("--center", default=None, help="rig centre x,y,z in mm (default: sphere fit)")
    r.add_argument("--rig-to-world", default=None, help="3x3 rig→world rotation as JSON (default identity)")
    r.add_argument("--albedo-normal", default="0,0,1", help="reference world normal (x,y,z, non-zero) of the albedo proxy")
    r.add_argument("--batch", type=int_range(1, 4096), default=16, help="rotations relit per matrix product, 1-4096 (default 16)")
    r.add_argument("--device", type=torch_device, default="cpu", help="cpu (default), cuda, cuda:N or auto")
    r.set_defaults(func=_cmd_relight)


def _floats(text: str, n: int, name: str) -> np.ndarray:
    try:
        vals = np.array([float(x) for x in text.split(",")])
    except ValueError as exc:
        raise ValueError(f"{name}: expected {n} comma-separated numbers, got {text!r}") from exc
    if vals.shape != (n,) or not np.all(np.isfinite(vals)):
        raise ValueError(f"{name}: expected {n} comma-separated numbers, got {text!r}")
    return vals


def _json_arg(text: str, name: str = "option") -> object:
    p = Path(text)
    try:
        if p.suffix == ".json" and p.is_file():
            return json.loads(p.read_text(encoding="utf-8"))
        return json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{name}: not JSON and not a readable .json file: {text!r} ({exc})") from exc


def _matrices(text: str, name: str) -> np.ndarray:
    """A 3x3 matrix or a list of them from JSON text or a .json file, as (K, 3, 3) float64."""
    doc = _json_arg(text, name)
    try:
        m = np.asarray(doc, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected numbers in a 3x3 matrix or a list of them ({exc})") from exc
    return m[None] if m.ndim == 2 else m


def parse_rotations(rotations: int | None, env_to_world: str | None) -> np.ndarray:
    from hdri.sphere import check_rotation, rotation_y

    if env_to_world is not None:
        m = _matrices(env_to_world, "--env-to-world")
        if m.ndim != 3 or m.shape[1:] != (3, 3) or len(m) == 0:
            raise ValueError(f"--env-to-world: must be a 3x3 matrix or a list of them, got shape {m.shape}")
        try:
            return np.stack([check_rotation(x) for x in m])
        except ValueError:
            raise ValueError("--env-to-world: not a proper rotation (orthonormal, det +1); "
                             "give 3x3 rotation matrices") from None
    n = 1 if rotations is None else int(rotations)
    if n < 1:
        raise ValueError("--rotations must be at least 1")
    return np.stack([rotation_y(2.0 * math.pi * k / n) for k in range(n)])


def relight_to_dir(args: argparse.Namespace) -> dict:
    """The relight command as a function (also used by the tests); returns the weights.json document."""
    from tqdm import tqdm

    from datagen.olat.reader import load_stack, open_capture
    from datagen.olat.relight import Relighter, albedo_proxy, pick_device, to_images
    from datagen.olat.rig import LightRig
    from datagen.olat.weights import light_weights_batch
    from hdri.library import load_map
    from hdri.sphere import check_rotation
    from manifests import atomic_write, sha256_file
    from manifests.imageio import read_exr, write_exr, write_png

    # Everything is parsed and read before the first file is written.
    rotations = parse_rotations(args.rotations, args.env_to_world)
    normal = _floats(args.albedo_normal, 3, "--albedo-normal")
    if np.linalg.norm(normal) < 1e-9:
        raise ValueError("--albedo-normal: the reference normal must not be the zero vector; e.g. 0,0,1")
    centre = None if args.center is None else _floats(args.center, 3, "--center")
    r2w = None
    if args.rig_to_world is not None:
        r2w = _matrices(args.rig_to_world, "--rig-to-world")
        if r2w.shape != (1, 3, 3):
            raise ValueError(f"--rig-to-world: expected one 3x3 matrix, got shape {r2w.shape}")
        try:
            r2w = check_rotation(r2w[0])
        except ValueError:
            raise ValueError("--rig-to-world: not a proper rotation (orthonormal, det +1); "
                             "give the rig's 3x3 rotation") from None
    pick_device(args.device)
    capture = open_capture(args.olat, args.camera, args.subject, args.lights)
    bad = [int(x) for x in args.bad_frames]
    unknown = [b for b in bad if not 0 <= b < capture.lights.n_frames]
    if unknown:
        raise ValueError(f"--bad-frames: frame(s) {unknown} do not exist; the light pattern has frames "
                         f"0-{capture.lights.n_frames - 1}")
    rig = LightRig.from_positions(capture.lights.positions_mm, centre, r2w)
    env = load_map(Path(args.hdri)).astype(np.float64)
    cell_map = None if args.cell_map is None else read_exr(args.cell_map)
    stack = load_stack(capture, bad, args.downsample)
    dirs = rig.directions_world
    out = Path(args.out)
    relighter = Relighter(stack, args.device)
    images = []
    hdri_sha = sha256_file(args.hdri)
    for s in tqdm(range(0, len(rotations), args.batch), desc="relight", unit="batch"):
        rots = rotations[s : s + args.batch]
        w = light_weights_batch(env, dirs, rots, basis=args.basis, cell_map=cell_map, valid=stack.valid)
        relit = to_images(relighter.relight(w, args.exposure), stack.height, stack.width)
        for j, (r, img, wk) in enumerate(zip(rots, relit, w, strict=True)):
            k = s + j
            write_exr(out / f"relit_{k:04d}.exr", img)
            write_png(out / f"relit_{k:04d}.png", img, srgb=True)
            images.append({"index": k, "exr_path": f"relit_{k:04d}.exr", "png_path": f"relit_{k:04d}.png",
                           "hdri": str(args.hdri), "hdri_sha256": hdri_sha, "env_to_world": r.tolist(),
                           "exposure": float(args.exposure), "weights": wk.tolist()})
    albedo = albedo_proxy(stack, dirs, reference_normal=tuple(normal), basis=args.basis, cell_map=cell_map,
                          device=args.device)
    write_exr(out / "albedo.exr", albedo)
    doc = {
        "capture": {"root": str(args.olat), "camera": capture.camera, "capture_id": capture.capture_id,
                    "bad_frames": bad, "downsample": args.downsample, "size_px": [stack.width, stack.height]},
        "rig": {**rig.to_json(), "n_lights": rig.n_lights, "valid_lights": stack.valid.tolist()},
        "basis": "cell_map" if cell_map is not None else args.basis,
        "cell_map": None if args.cell_map is None else str(args.cell_map),
        "weights_units": "radiance*sr (irradiance of light i facing it); relit = exposure * sum_i w_i * OLAT_i",
        "albedo": {"path": "albedo.exr", "reference_normal": normal.tolist()},
        "images": images,
    }
    atomic_write(out / "weights.json", json.dumps(doc, indent=1))
    return doc


def _cmd_relight(args: argparse.Namespace) -> int:
    doc = relight_to_dir(args)
    print(f"wrote {len(doc['images'])} relit images, albedo.exr and weights.json to {args.out}")
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from datagen.olat.synth import SynthConfig, write_synth_subject

    scan = None
    if args.scan is not None:
        try:
            from renderers.scan import load_scan

            load_scan(args.scan)  # validates the folder now, with the scan module's own error message
        except NotImplementedError as exc:
            raise ValueError(f"--scan needs renderers.scan.load_scan, which is not implemented yet ({exc})") from exc
        scan = str(Path(args.scan).resolve())
    cfg = SynthConfig(cameras=args.cameras, resolution_px=args.resolution, seed=args.seed, spp=args.spp, scan=scan)
    summary = write_synth_subject(args.out, cfg)
    print(f"wrote synthetic subject {summary['capture_id']} ({len(summary['cameras'])} cameras) to {args.out}")
    return 0
