"""``datagen olat synth`` and ``datagen olat relight``."""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datagen.olat.relight import HALF_KERNELS, STORAGE_MODES
from manifests.cli_types import int_list, int_range, out_dir, positive_float, positive_int, torch_device

log = logging.getLogger(__name__)

WEIGHTS_NAME = "weights.json"  # written last: an output folder of `olat relight` holds it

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
hdri, env_to_world, exposure, the Nx3 weights). DIR is written whole: staged beside it and swapped in at the
end (an earlier relight there is replaced; a folder holding other files is refused); a second relight into
the same DIR while one runs is refused (lock .DIR.lock beside it).

examples:
  # 8 rotations about +Y, evenly spaced yaw
  datagen olat relight --olat /data/FaceOLAT --subject 001 --camera Cam07 --hdri sunset.exr --rotations 8 --out out/
  # one given rotation, exact parity with the official Voronoi cells
  datagen olat relight --olat /data/FaceOLAT --subject 001 --camera Cam07 --hdri sunset.exr \\
      --env-to-world '[[1,0,0],[0,1,0],[0,0,1]]' --cell-map voronoi_indices.exr --out out/
  # the AVIF release as published (gamma 2.2, offset detected), the official 256 rotations at 1/4 resolution
  datagen olat relight --olat /data/FaceOLAT_AVIF --subject ID20003 --camera Cam06 --hdri grace_cathedral.exr \\
      --rotations 256 --downsample 4 --out out/
  # full 2160x4096 frames within 8 GB: the float16 stack spills to an 18 GB file on --spill-dir (default: --out)
  datagen olat relight --olat /data/FaceOLAT_AVIF --subject ID20003 --camera Cam06 --hdri sunset.exr --rotations 64 \\
      --max-memory-gb 8 --spill-dir /scratch --out out4k/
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
    s.add_argument("--release", choices=["faceolat-avif"], default=None,
                   help="write the subject exactly as FaceOLAT is released: portrait frames (width --resolution, "
                        "height x4096/2160), gamma 2.2 after an inverse colour matrix, AVIF q95, 350 files, plus "
                        "its linear truth under ROOT/groundtruth (see docs/olat.md)")
    s.add_argument("--extra-frame", choices=["end", "start"], default="end",
                   help="with --release: where the 350th file is (end: file = frame + 1; start: file = frame + 2)")
    s.add_argument("--bit-depth", type=int, choices=[8, 10, 12], default=8, help="with --release: AVIF bits (default 8)")
    s.add_argument("--no-colour-calibration", action="store_true",
                   help="with --release: keep the camera's raw colours (the official --no-color-calibration form); "
                        "read it with --colour-matrix ROOT/colorcalib.mat")
    s.add_argument("--capture-id", default=None, help="with --release: capture id (default ID20001, or the scan id)")
    s.set_defaults(func=_cmd_synth)

    r = osub.add_parser("relight", help="relight one subject-camera stack under an HDRI", epilog=RELIGHT_EPILOG + READ_HELP,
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
    r.add_argument("--batch", type=int_range(1, 4096), default=16, help="rotations relit per matrix product, 1-4096 (default 16; --storage spill and stream "
                        "take as many as fit --max-memory-gb, to pass over the frames fewer times)")
    r.add_argument("--device", type=torch_device, default="cpu", help="cpu (default), cuda, cuda:N or auto")
    r.add_argument("--storage", choices=["auto", *STORAGE_MODES], default="auto",
                   help="the stack in memory as float32, float16 (half the memory), spill (float16 in a file on "
                        "--spill-dir, decoded once and read back one pixel tile at a time: 6·lights·pixels bytes of "
                        "disk, ~2 tiles of memory) or stream (no stack: frames decoded again for every batch); "
                        "auto: float32, float16, then spill if --spill-dir has room, else stream, the first that fits "
                        "--max-memory-gb. docs/olat.md has the memory formulas")
    r.add_argument("--max-memory-gb", type=positive_float, default=8.0,
                   help="memory bound in GB for --storage auto, > 0 (default 8)")
    r.add_argument("--spill-dir", type=Path, default=None,
                   help="folder for the spill file (default: --out); it is unlinked as soon as it is opened, so "
                        "nothing stays there, even after a crash")
    r.add_argument("--half-kernel", choices=list(HALF_KERNELS), default="auto",
                   help="float16/spill product: native float16 GEMM (CPUs with AVX512-FP16/AMX-FP16), widen (tiles "
                        "widened to float32) or auto (native where the CPU flags have it); recorded in weights.json")
    add_read_arguments(r)
    r.set_defaults(func=_cmd_relight)


READ_HELP = """
reading a release (recorded in weights.json / the manifest):
  --transfer        gamma2.2 (default for .avif: the official colour-calibration step writes x ** (1/2.2)),
                    linear (default for .exr; the official relighting script's default), srgb (its --srgb-input)
  --colour-matrix   the official colorcalib.mat (4x4 text [[M, black], [0 0 0 1]]; a MATLAB file or
                    {"matrix", "black_level"} JSON also work): linear = M (exposure * curve(x) - black)
  --capture-exposure F / --exposure-table JSON: re-exposure per capture (default: the official x2 for
                    ID20088..ID20116; table rows {"prefix": "ID2", "first": 88, "last": 116, "factor": 2})
  --frame-offset N  file number = pattern frame + N (default: detected from the full-lit frames)
"""


def add_read_arguments(p: argparse.ArgumentParser) -> None:
    """The options that say how a release's files are read (shared with ``datagen pairs olat``)."""
    from datagen.olat.codec import TRANSFERS

    g = p.add_argument_group("reading a release")
    g.add_argument("--transfer", choices=TRANSFERS, default=None,
                   help="transfer curve of the files (default: gamma2.2 for AVIF, linear for EXR)")
    g.add_argument("--colour-matrix", type=Path, default=None,
                   help="colour matrix with black level, the official colorcalib.mat form (default: none)")
    g.add_argument("--capture-exposure", type=float, default=None,
                   help="re-exposure factor of the capture (default: from --exposure-table)")
    g.add_argument("--exposure-table", default=None,
                   help="JSON text or .json file of re-exposure rows; 'none' for no table (default: official x2 for ID20088-ID20116)")
    g.add_argument("--frame-offset", type=int, default=None,
                   help="file number = pattern frame + N (default: detected per capture from the full-lit frames)")


def read_options_from(args: argparse.Namespace):
    from datagen.olat.calibration import load_colour_calibration
    from datagen.olat.reader import DEFAULT_EXPOSURE_TABLE, ReadOptions, parse_exposure_table

    colour = None if args.colour_matrix is None else load_colour_calibration(args.colour_matrix)
    if args.exposure_table is None:
        table = DEFAULT_EXPOSURE_TABLE
    elif str(args.exposure_table).lower() == "none":
        table = ()
    else:
        table = parse_exposure_table(_json_arg(args.exposure_table), "--exposure-table")
    return ReadOptions(args.transfer, colour, args.capture_exposure, table, args.frame_offset)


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


@dataclass(frozen=True)
class _RelightInputs:
    """Everything ``olat relight`` reads and checks before it writes a file."""

    rotations: np.ndarray  # (K, 3, 3) env_to_world
    normal: np.ndarray  # reference normal of the albedo proxy
    bad: list[int]
    capture: Any  # datagen.olat.reader.OlatCapture
    rig: Any  # datagen.olat.rig.LightRig
    size_hw: tuple[int, int]  # after --downsample
    valid: np.ndarray  # (lights,) bool
    env: np.ndarray  # the HDRI, float64
    hdri_sha256: str
    cell_map: np.ndarray | None


@dataclass(frozen=True)
class _Storage:
    mode: str  # float32, float16, spill or stream
    batch: int  # rotations per pass (per matrix product)
    half_kernel: str


def _relight_inputs(args: argparse.Namespace) -> _RelightInputs:
    """Parse the options and open the capture: everything that can be wrong with the inputs fails here."""
    from datagen.olat.reader import open_capture
    from datagen.olat.relight import pick_device
    from datagen.olat.rig import LightRig
    from hdri.library import load_map
    from hdri.sphere import check_rotation
    from manifests import sha256_file
    from manifests.imageio import read_exr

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
    bad = [int(x) for x in args.bad_frames]
    capture = open_capture(args.olat, args.camera, args.subject, args.lights, read_options_from(args), bad)
    unknown = [b for b in bad if not 0 <= b < capture.lights.n_frames]
    if unknown:
        raise ValueError(f"--bad-frames: frame(s) {unknown} do not exist; the light pattern has frames "
                         f"0-{capture.lights.n_frames - 1}")
    rig = LightRig.from_positions(capture.lights.positions_mm, centre, r2w)
    h, w = capture.image_size(bad)
    bad_set = set(bad)
    valid = np.array([int(f) not in bad_set for f in capture.lights.frame_of_light()])
    env = load_map(Path(args.hdri)).astype(np.float64)
    cell_map = None if args.cell_map is None else read_exr(args.cell_map)
    return _RelightInputs(rotations, normal, bad, capture, rig, (h // args.downsample, w // args.downsample), valid,
                          env, sha256_file(args.hdri), cell_map)


def _relight_storage(args: argparse.Namespace, inp: _RelightInputs, spill_dir: Path) -> _Storage:
    """How the stack is held (--storage, or the first mode that fits --max-memory-gb) and rotations per pass."""
    from datagen.olat.relight import memory_bytes, resolve_half_kernel, spill_bytes

    pixels = inp.size_hw[0] * inp.size_hw[1]
    n_valid = inp.capture.lights.n_lights
    budget = int(args.max_memory_gb * 2**30)
    batch = int(args.batch)
    mode = args.storage
    if mode == "auto":
        mode = next((m for m in ("float32", "float16") if memory_bytes(n_valid, pixels, batch, m) <= budget), None)
        if mode is None:
            spill_dir.mkdir(parents=True, exist_ok=True)
            roomy = shutil.disk_usage(spill_dir).free >= spill_bytes(n_valid, pixels)
            mode = "spill" if roomy and memory_bytes(n_valid, pixels, 1, "spill") <= budget else "stream"
            if not roomy:
                log.warning("--spill-dir %s has less than the %.1f GiB a spilled stack needs: streaming instead "
                            "(every batch decodes the frames again)", spill_dir, spill_bytes(n_valid, pixels) / 2**30)
    if mode in ("stream", "spill"):
        # Outputs per pass: as many as fit the bound (not --batch). Streaming decodes all frames once per pass and a
        # spilled stack is read back once per pass, so the fewer passes the better.
        room = budget - memory_bytes(n_valid, pixels, 0, mode)
        fit = max(1, room // (24 * pixels) - 1)  # 12·P per output, twice while it is converted to images
        batch = max(1, min(fit, len(inp.rotations)))
        log.info("%s mode: %d outputs per pass (%.1f GB bound)", mode, batch,
                 memory_bytes(n_valid, pixels, batch + 1, mode) / 2**30)
    return _Storage(mode, batch, resolve_half_kernel(getattr(args, "half_kernel", "auto")))


def _relight_images(args: argparse.Namespace, inp: _RelightInputs, st: _Storage, stage: Path,
                    spill_dir: Path) -> tuple[list[dict], np.ndarray]:
    """Relight every rotation into ``stage`` (relit_XXXX.exr/.png); returns the image records and the albedo
    proxy (from the unit environment, riding along in the first pass when the stack is not held in memory)."""
    from datagen.olat.reader import load_stack
    from datagen.olat.relight import (
        Relighter,
        SpilledStack,
        albedo_from_uniform,
        relight_stream,
        to_images,
        uniform_weights,
    )
    from datagen.olat.weights import light_weights_batch
    from manifests.imageio import write_exr, write_png
    from manifests.progress import tqdm

    h, w = inp.size_hw
    capture, dirs, valid = inp.capture, inp.rig.directions_world, inp.valid
    omega = uniform_weights(dirs, valid, basis=args.basis, cell_map=inp.cell_map)
    uniform_w = np.repeat(omega[None, :, None], 3, axis=2)
    relighter = None
    if st.mode == "spill":
        if args.device != "cpu":
            log.warning("--storage spill multiplies on the CPU; --device %s is not used", args.device)
        relighter = SpilledStack(capture.iter_olat(inp.bad, args.downsample), capture.lights.n_lights, h * w, spill_dir,
                                 half_kernel=st.half_kernel, progress=True)
    elif st.mode != "stream":
        stack = load_stack(capture, inp.bad, args.downsample, dtype=np.float16 if st.mode == "float16" else np.float32)
        relighter = Relighter(stack, args.device, half_kernel=st.half_kernel)
    images, albedo = [], None
    one_pass = st.mode in ("stream", "spill")  # each pass decodes the frames or reads the file once
    try:
        for s in tqdm(range(0, len(inp.rotations), st.batch), desc="relight", unit="batch"):
            rots = inp.rotations[s : s + st.batch]
            wts = light_weights_batch(inp.env, dirs, rots, basis=args.basis, cell_map=inp.cell_map, valid=valid)
            extra = one_pass and s == 0  # the unit environment rides along in the first pass (albedo proxy)
            wall = np.concatenate([wts * args.exposure, uniform_w]) if extra else wts * args.exposure
            if st.mode == "stream":
                planar = relight_stream(capture.iter_olat(inp.bad, args.downsample), capture.lights.n_lights, h * w,
                                        wall, 1.0, valid)
            else:
                planar = relighter.relight(wall, 1.0)
            relit = to_images(planar, h, w)
            planar = None
            if extra:
                albedo = albedo_from_uniform(relit[-1], dirs, omega, reference_normal=tuple(inp.normal))
                relit = relit[:-1]
            for j, (r, img, wk) in enumerate(zip(rots, relit, wts, strict=True)):
                k = s + j
                write_exr(stage / f"relit_{k:04d}.exr", img)
                write_png(stage / f"relit_{k:04d}.png", img, srgb=True)
                images.append({"index": k, "exr_path": f"relit_{k:04d}.exr", "png_path": f"relit_{k:04d}.png",
                               "hdri": str(args.hdri), "hdri_sha256": inp.hdri_sha256, "env_to_world": r.tolist(),
                               "exposure": float(args.exposure), "weights": wk.tolist()})
            relit = None
        if albedo is None:
            albedo = albedo_from_uniform(to_images(relighter.relight(uniform_w), h, w)[0], dirs, omega,
                                         reference_normal=tuple(inp.normal))
    finally:
        if isinstance(relighter, SpilledStack):
            relighter.close()
    return images, albedo


def _weights_doc(args: argparse.Namespace, inp: _RelightInputs, st: _Storage, images: list[dict]) -> dict:
    from datagen.olat.relight import memory_bytes

    h, w = inp.size_hw
    rig = inp.rig
    return {
        "capture": {"root": str(args.olat), **inp.capture.record(),
                    "bad_frames": inp.bad, "downsample": args.downsample, "size_px": [w, h]},
        "storage": {"mode": st.mode, "batch": st.batch,
                    "bound_bytes": memory_bytes(inp.capture.lights.n_lights, h * w, st.batch + 1, st.mode),
                    "half_kernel": st.half_kernel if st.mode in ("float16", "spill") else None},
        "rig": {**rig.to_json(), "n_lights": rig.n_lights, "valid_lights": inp.valid.tolist()},
        "basis": "cell_map" if inp.cell_map is not None else args.basis,
        "cell_map": None if args.cell_map is None else str(args.cell_map),
        "weights_units": "radiance*sr (irradiance of light i facing it); relit = exposure * sum_i w_i * OLAT_i",
        "albedo": {"path": "albedo.exr", "reference_normal": inp.normal.tolist()},
        "images": images,
    }


def relight_to_dir(args: argparse.Namespace) -> dict:
    """The relight command as a function (also used by the tests); returns the weights.json document.

    Stages: read and check every input (nothing written yet), choose the storage, relight into a staging
    folder beside ``--out``, write albedo.exr and weights.json (last), then swap the folder in whole
    (``manifests.writers.staged_output``: one writer per ``--out``, a crash leaves the earlier output)."""
    from manifests import atomic_write
    from manifests.imageio import write_exr
    from manifests.writers import staged_output

    inp = _relight_inputs(args)
    with staged_output(Path(args.out), WEIGHTS_NAME) as stage:
        spill_dir = Path(args.spill_dir) if getattr(args, "spill_dir", None) is not None else stage
        st = _relight_storage(args, inp, spill_dir)
        images, albedo = _relight_images(args, inp, st, stage, spill_dir)
        write_exr(stage / "albedo.exr", albedo)
        doc = _weights_doc(args, inp, st, images)
        atomic_write(stage / WEIGHTS_NAME, json.dumps(doc, indent=1))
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
    if args.release is not None:
        from datagen.olat.release import ReleaseConfig, release_size, write_synth_release

        cfg = SynthConfig(cameras=args.cameras, resolution_px=args.resolution, seed=args.seed, spp=args.spp, scan=scan,
                          height_px=release_size(args.resolution)[1])
        rcfg = ReleaseConfig(bit_depth=args.bit_depth, extra_frame=args.extra_frame,
                             colour_calibrated=not args.no_colour_calibration)
        summary = write_synth_release(args.out, cfg, rcfg, args.capture_id)
        print(f"wrote {summary['capture_id']} ({len(summary['cameras'])} cameras) in the FaceOLAT AVIF release form to "
              f"{args.out} (file = frame + {summary['frame_offset']})")
        return 0
    cfg = SynthConfig(cameras=args.cameras, resolution_px=args.resolution, seed=args.seed, spp=args.spp, scan=scan)
    summary = write_synth_subject(args.out, cfg)
    print(f"wrote synthetic subject {summary['capture_id']} ({len(summary['cameras'])} cameras) to {args.out}")
    return 0
