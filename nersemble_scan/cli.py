"""``nersemble-scan``: convert NeRSemble captures into a relightable scan release (docs/nersemble_scan.md)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from datagen.errors import EXIT_STATUSES, CliParser, InputError, configure_logging, run_cli
from manifests.cli_types import float_range, int_list, int_range, out_dir, out_file, positive_float, positive_int, shard

EPILOG = """\
examples:
  nersemble-scan synth --out fixture --subjects 2                 # official v2 layout (mp4) + geometry + ground truth
  nersemble-scan synth --out fixture_v1 --layout v1 --lightings sunrise courtyard uniform
  nersemble-scan synth --out fixture_l --material lambertian       # diffuse-only renders (no highlights)
  nersemble-scan select --nersemble fixture --out sel.parquet      # subjects, sequence, neutral frame, reasons
  nersemble-scan build --nersemble fixture --geometry fixture/geometry --out RELEASE \\
      --sequence EXP-2-eyes --texture-size 256                    # fuse, fit the light, write scans + manifest
  nersemble-scan build ... --shard 0/4                             # one of 4 shards; then: nersemble-scan package RELEASE
  nersemble-scan verify RELEASE                                    # hashes, manifest, every scan loads

""" + EXIT_STATUSES


def _ids(ids: tuple[int, ...] | None) -> tuple[int, ...]:
    return tuple(ids or ())


def _selection_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--nersemble", required=True, help="NeRSemble root (NNN/calibration, NNN/sequences, metadata csv)")
    p.add_argument("--subjects", type=int_list,
                   help="comma-separated participant ids to include (overrides metadata exclusion)")
    p.add_argument("--exclude", type=int_list, help="comma-separated participant ids to exclude")
    p.add_argument("--sequence", help="sequence name (default: among the face sequences the metadata marks available "
                   "and that have --min-views cameras, the first of EXP-1-head, EXP-2-eyes, FREE, else the first by "
                   "name; never BACKGROUND or GLASSES)")
    p.add_argument("--min-views", type=int_range(1, 16), default=8,
                   help="skip a subject with fewer cameras' images (partial download), 1-16; default 8")
    p.add_argument("--frame", type=int_range(0), help="frame index >= 0 for every subject (default: neutral-frame criterion)")
    p.add_argument("--frames-json", help='JSON file {"pid": frame} with per-subject frames')
    p.add_argument("--detector", default="mediapipe",
                   help="landmark detector for the neutral-frame criterion (datagen.landmarks name, or none)")


def _folder(path: str | None, option: str, what: str) -> None:
    """An input folder exists (checked before any work or file)."""
    if path is not None and not Path(path).is_dir():
        raise InputError(option if not path else path, f"no such folder ({option}: {what})", "check the path")


def _selection_config(args):
    from nersemble_scan.select import SelectionConfig

    frames = {}
    if args.frames_json:
        try:
            with open(args.frames_json, encoding="utf-8") as fh:
                doc = json.load(fh)
            frames = {int(k): int(v) for k, v in doc.items()}
        except (ValueError, TypeError, AttributeError) as exc:
            raise InputError(args.frames_json, f"not a JSON object of participant id -> frame ({exc})",
                             'write e.g. {"17": 40}') from None
        if any(v < 0 for v in frames.values()):
            raise InputError(args.frames_json, "frame indices must be >= 0", "fix the file")
    return SelectionConfig(sequence=args.sequence, frame=args.frame, frames=frames, include=_ids(args.subjects),
                           exclude=_ids(args.exclude), min_views=args.min_views)


def _detector(args):
    from nersemble_scan.select import LazyLandmarks

    return None if args.detector in ("none", "") else LazyLandmarks(args.detector)


def cmd_synth(args) -> int:
    from nersemble_scan.synth import LIGHTING_SEQUENCES, SynthConfig, write_fixture

    lightings = tuple(args.lightings)
    pids = write_fixture(args.out, SynthConfig(subjects=args.subjects, seed=args.seed, image_height_px=args.height,
                                               texture_size_px=args.texture_size, spp=args.spp, layout=args.layout,
                                               lightings=lightings, missing_views=tuple(args.missing_views),
                                               material=args.material, specular_roughness=args.roughness,
                                               specular_f0=args.specular_f0,
                                               subsurface_blur_px=args.subsurface_blur))
    seqs = ", ".join(f"{s} = {k}" for s, k in zip(LIGHTING_SEQUENCES, lightings, strict=False))
    print(f"wrote {len(pids)} synthetic subjects ({args.layout} layout; {seqs}) to {args.out}")
    return 0


def cmd_select(args) -> int:
    from nersemble_scan.select import select_subjects, write_selection

    _folder(args.nersemble, "--nersemble", "the NeRSemble root")
    cfg = _selection_config(args)
    rows = select_subjects(args.nersemble, cfg, _detector(args))
    write_selection(args.out, rows, cfg)
    for r in rows:
        print(f"{r.pid:03d} {'yes' if r.selected else 'no '} {r.reason}; {r.sequence} {r.frame} {r.frame_reason}")
    return 0


LIGHT_KINDS = ("lambertian", "reflection")  # release.LIGHT_KINDS (not imported here: the parser stays light)


def _light_jobs(args):
    """``release.LightJobs`` from ``--light-albedo`` / ``--light-specular`` (unset: LightJobs' defaults) or the
    shorthand ``--[no-]light-reflection`` (every job)."""
    from nersemble_scan.release import LightJobs

    if args.light_reflection is not None:
        if args.light_albedo is not None or args.light_specular is not None:
            raise InputError("--light-reflection", "sets every job's light: not with --light-albedo / "
                             "--light-specular", "give either the shorthand or the per-job options")
        return LightJobs.every("reflection" if args.light_reflection else "lambertian")
    default = LightJobs()
    return LightJobs(args.light_albedo or default.albedo, args.light_specular or default.specular)


def cmd_build(args) -> int:
    from nersemble_scan.fusion import FusionConfig
    from nersemble_scan.release import BuildConfig, build_release

    cfg = BuildConfig(texture_size_px=args.texture_size, output_size_px=args.map_size, delighter=args.delighter,
                      analysis_size_px=args.analysis_size,
                      delighter_path=args.delighter_path, light_fit=args.light_fit,
                      light_jobs=_light_jobs(args), white_level=args.white_level,
                      clean=args.clean, fusion=FusionConfig(texture_size_px=args.texture_size),
                      min_views=args.min_views, texture_format=args.texture_format, specular=args.specular,
                      normals=args.normals, landmark_detector=None if args.detector in ("none", "") else args.detector)
    _folder(args.nersemble, "--nersemble", "the NeRSemble root")
    _folder(args.geometry, "--geometry", "the folder of <pid>.obj/.ply meshes")
    i, n = args.shard
    res = build_release(args.nersemble, args.geometry, args.out, cfg, _selection_config(args), workers=args.workers,
                        executor=args.executor, shard_index=i, shard_count=n, detector=_detector(args),
                        ray_address=args.ray_address)  # -q turns the bar off (manifests.progress)
    print(json.dumps(asdict(res)))
    if res.produced + res.skipped == 0:
        print(f"nersemble-scan: error: no subject was converted; see {args.out}/failures/ and "
              f"{args.out}/selection.parquet", file=sys.stderr)
        return 1
    return 1 if res.failed else 0


def cmd_package(args) -> int:
    from nersemble_scan.release import package_release

    _folder(args.release, "RELEASE", "the release folder")
    _folder(args.nersemble, "--nersemble", "the NeRSemble root")
    failed = package_release(args.release, args.nersemble)
    print(f"packaged {args.release}")
    for sid, why in failed.items():  # named on stderr (also with -q), as the build names them
        print(f"nersemble-scan: scan {sid} failed: {why.splitlines()[0] if why else ''}", file=sys.stderr)
    if failed and not args.allow_failures:
        print(f"nersemble-scan: error: {len(failed)} participant(s) failed and are not in the release (the card lists "
              "them); fix them and rerun the build, or pass --allow-failures to package without them",
              file=sys.stderr)
        return 1
    return 0


def cmd_verify(args) -> int:
    from nersemble_scan.release import verify_release

    _folder(args.release, "RELEASE", "the release folder")
    problems = verify_release(args.release)
    for p in problems:
        print(p)
    print("OK" if not problems else f"{len(problems)} problem(s)")
    return 1 if problems else 0


def build_parser() -> argparse.ArgumentParser:
    parser = CliParser(prog="nersemble-scan", description=__doc__, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output; tracebacks of errors")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("synth", help="write a synthetic NeRSemble capture (16 cameras) with ground truth")
    p.add_argument("--out", required=True, type=out_dir, help="fixture folder to write")
    p.add_argument("--subjects", type=int_range(1, 999), default=2, help="subjects, 1-999 (default 2)")
    p.add_argument("--seed", type=int_range(0), default=0, help="seed >= 0 (default 0)")
    p.add_argument("--height", type=int_range(16, 4096), default=192,
                   help="image height in px, 16-4096 (width = height*2200/3208; default 192)")
    p.add_argument("--texture-size", type=int_range(16, 8192), default=256,
                   help="ground-truth texture size in px, 16-8192 (default 256)")
    p.add_argument("--spp", type=int_range(1, 2**24), default=64,
                   help="samples per pixel, rendered exactly (low-discrepancy sampler at 4, 16, 64, 256; default 64)")
    p.add_argument("--layout", default="v2", choices=("v2", "v1"),
                   help="v2: calibration/ + mp4 videos (nersemble-data); v1: camera_params.json + PNG frames")
    p.add_argument("--lightings", nargs="+", default=["uniform", "sunrise"], metavar="NAME",
                   help="one sequence per lighting (EXP-1-head, EXP-2-eyes, ... in order): 'uniform' or a bundled "
                   "HDRI (sunrise, courtyard, sunset, city, forest, interior, night, studio); default uniform sunrise")
    p.add_argument("--missing-views", nargs="*", type=int_range(0, 16), default=[], metavar="N",
                   help="per subject (001 first): leave out the last N cameras' images (0-16), like a partial download")
    p.add_argument("--material", default="skin", choices=("skin", "lambertian"),
                   help="skin: the head's specular map (T-zone higher), GGX lobe and normal map (default); "
                   "lambertian: diffuse only (the fixture before issue 20)")
    p.add_argument("--roughness", type=float_range(0.02, 1.0), default=0.35,
                   help="skin: GGX roughness r (alpha = r^2), 0.02-1 (default 0.35)")
    p.add_argument("--specular-f0", type=float_range(0.0, 1.0), default=0.08,
                   help="skin: k_s = specular map x F0, 0-1 (default 0.08: T-zone k_s 0.08, cheeks ~0.05)")
    p.add_argument("--subsurface-blur", type=float_range(0.0, 64.0), default=0.0, metavar="PX",
                   help="skin: the diffuse term sees the normal map blurred by this sigma in texels (0 = off)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("select", help="write the selection table (subjects, sequence, frame, reasons)")
    _selection_args(p)
    p.add_argument("--out", required=True, type=out_file, help="output .parquet file")
    p.set_defaults(func=cmd_select)

    p = sub.add_parser("build", help="convert subjects into RELEASE/<scan_id>/ scans and package the release",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _selection_args(p)
    p.add_argument("--geometry", required=True, help="folder with <pid:03d>.obj/.ply meshes (NeRSemble world frame)")
    p.add_argument("--out", required=True, type=out_dir, help="release folder (new, or a build to resume)")
    p.add_argument("--texture-size", type=int_range(16, 16384), default=4096,
                   help="UV texture size in px the diffuse albedo is fused from the views at, 16-16384 (default 4096, "
                   "the paper's 4K; about 6 GB peak RSS for 16 views at 2200 x 3208)")
    p.add_argument("--analysis-size", type=int_range(16, 16384), default=1024,
                   help="the light, specular and normal fits run on a fusion at min(texture, this) size (default "
                   "1024); a larger texture is fused from the views at its own size, streamed")
    p.add_argument("--map-size", type=int_range(16, 16384),
                   help="written map size in px, 16-16384 (upsampled with a plain resampler), e.g. 4096")
    p.add_argument("--delighter", default="none", choices=("none", "folder", "torchscript"))
    p.add_argument("--delighter-path", help="predictions folder (folder) or model file (torchscript; trusted only)")
    p.add_argument("--light-fit", default="env", choices=("env", "sh", "none"),
                   help="env: visibility-aware equirect light (default); sh: order-2 SH, no shadows; none")
    p.add_argument("--light-albedo", choices=("auto", *LIGHT_KINDS), default=None,
                   help="with --light-fit env: the light the diffuse albedo is divided by: reflection (the views' "
                   "GGX reflection modelled in the light fit, so the sky mirrored by a dark face is not taken for sky "
                   "light), lambertian, or auto (the default: reflection where the release's k_s is at least 0.3 of "
                   "its albedo on skin, a dark head; docs/nersemble_scan.md, 'A light per job')")
    p.add_argument("--light-specular", choices=LIGHT_KINDS, default=None,
                   help="with --light-fit env: the light the specular stage starts from and holds "
                   "(default reflection); a light other than the albedo's is fitted as well")
    p.add_argument("--light-reflection", action=argparse.BooleanOptionalAction, default=None,
                   help="with --light-fit env: every job on the reflection-modelled light (--light-reflection) or on "
                   "the Lambertian one (--no-light-reflection); not with --light-albedo / --light-specular")
    p.add_argument("--specular", default="estimate", choices=("estimate", "none"),
                   help="estimate: specular albedo map + roughness from the views under the fitted light (default; "
                   "with --light-fit env, else the default map); none: the default map (k_s 0.028, roughness 0.35)")
    p.add_argument("--normals", default="auto", choices=("auto", "estimate", "flat"),
                   help="estimate: tangent-space normal detail from the shading under the fitted light and, with "
                   "--specular estimate, the views' highlights, with normal_confidence.png (needs --light-fit env); "
                   "flat: the mesh's normals; auto (default): per subject, estimate where the light fit is env and "
                   "the views' pixel footprint on the skin (and the analysis texel) is at most 0.75 mm, half the "
                   "normal stage's 1.5 mm high-pass, else flat (recorded in nersemble_scan.json 'normals' and the card)")
    p.add_argument("--texture-format", default="exr", choices=("exr", "png"),
                   help="exr: unclipped linear albedo + clipped PNG preview (default); png: clipped")
    p.add_argument("--white-level", type=positive_float, default=1.0,
                   help="image value of a white frontal surface, > 0 (default 1)")
    p.add_argument("--clean", default="auto", choices=("auto", "always", "never"))
    p.add_argument("--workers", type=positive_int, default=1, help="worker processes, >= 1 (default 1)")
    p.add_argument("--executor", default="local", choices=("local", "ray"))
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--shard", type=shard, default=(0, 1), metavar="I/N",
                   help="build only subjects with index %% N == I, 0 <= I < N (default 0/1)")
    p.set_defaults(func=cmd_build)

    p = sub.add_parser("package", help="write manifest, README card and checksums (after sharded builds)")
    p.add_argument("release")
    p.add_argument("--nersemble", help="NeRSemble root, for demographic columns from the metadata")
    p.add_argument("--allow-failures", action="store_true",
                   help="exit 0 although participants failed (unreadable downloads, failed conversions); they are "
                   "still named on stderr and in the card (default: exit 1)")
    p.set_defaults(func=cmd_package)

    p = sub.add_parser("verify", help="check a release: manifest, checksums, every scan loads")
    p.add_argument("release")
    p.set_defaults(func=cmd_verify)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The console script: every failure ends in one ``ERROR`` line and an exit status (datagen.errors)."""
    return run_cli("nersemble-scan", build_parser, argv, configure_logging)


if __name__ == "__main__":
    sys.exit(main())
