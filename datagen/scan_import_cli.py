"""`datagen scan import SRC... --out DIR`: scans as users hold them (OBJ + MTL, glTF/GLB, vertex-colour PLY/OBJ)
→ scan folders in the toolkit's format (pipeline: renderers.scan_import; format: docs/scan_format.md)."""

from __future__ import annotations

import argparse
import logging
import re
from pathlib import Path

from manifests.cli_types import InputError, int_range, out_dir

log = logging.getLogger(__name__)

EPILOG = """\
examples:
  datagen scan import Head.obj --out scans                      # scans/Head/ (units and axes found)
  datagen scan import Head.obj --out scans --up +z --front -y   # Z up, face toward -Y
  datagen scan import scan.glb bust.ply --out scans --units mm  # one folder per input
  datagen scan import Head.obj --out scans --normal-green directx
  datagen scan import Head.obj --out scans --normal-space object  # an object-space normal map, converted

Reads OBJ + MTL (map_Kd, map_Ks, map_Pr/Pr, norm/map_Bump/bump with -bm), glTF/GLB (baseColorTexture,
normalTexture, metallicRoughnessTexture) and PLY/OBJ with vertex colours and no UVs (unwrapped with xatlas,
colours baked into a --bake-size texture). Textures: JPEG, PNG (8/16-bit), TIFF (8/16/32-bit), EXR.
Colour maps are sRGB-decoded (float maps kept linear); specular, roughness and normal maps are plain values;
a normal map's green convention is detected (an integrability test), an object-space one refused unless
--normal-space object converts it.
Units: m / cm / mm from the head's size unless --units; axes: --up/--front, else glTF's own (+Y up, +Z front),
else a geometric guess (longest axis up, the nose's end front). Everything done is recorded in scan.json
"source" (transform, units, files with sha256, conversions per map); `datagen scan check` shows it.
Axes are +x -x +y -y +z -z.
"""


def _import(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from renderers.scan_import import ImportOptions, import_scan

    stems: dict[str, Path] = {}
    for src in args.sources:
        stem = (src.stem if src.suffix else src.name)
        if stem in stems:
            raise InputError(str(src), f"gives the same scan id {stem!r} as {stems[stem]}",
                             "import them into different --out folders")
        stems[stem] = src
    opts = ImportOptions(units=args.units, up=args.up, front=args.front, normal_green=args.normal_green,
                         normal_space=args.normal_space,
                         bake_px=args.bake_size, texture_format=args.format)
    for src in tqdm(args.sources, desc="scan import", unit="scan", disable=len(args.sources) < 2):
        print(import_scan(src, args.out, opts))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``scan import`` to the ``datagen scan`` group (renderers.scan_cli registers the group)."""
    from renderers.scan_cli import scan_subcommands
    from renderers.scan_import import AXES, UNITS_PER_METRE

    sub = scan_subcommands(subparsers)
    p = sub.add_parser("import", help="import user scans (OBJ+MTL, glTF/GLB, vertex-colour PLY) as scan folders",
                       description="Import textured head meshes as exported by scanning services and DCC tools "
                                   "into scan folders of the toolkit's format, one per input.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sources", nargs="+", type=Path, metavar="SRC", help="mesh files (.obj .gltf .glb .ply) or "
                   "folders holding exactly one")
    p.add_argument("--out", type=out_dir, required=True, help="output folder; one sub-folder per input (its stem)")
    p.add_argument("--units", choices=tuple(UNITS_PER_METRE), help="units of the source (default: detected from "
                   "the head's size: m, cm or mm)")
    p.add_argument("--up", choices=tuple(AXES), help="the source's up axis (give --front too)")
    p.add_argument("--front", choices=tuple(AXES), help="the axis the face looks along (e.g. --front -y)")
    p.add_argument("--normal-green", choices=("auto", "opengl", "directx"), default="auto",
                   help="green convention of the normal map (default auto: detected by an integrability test)")
    p.add_argument("--normal-space", choices=("auto", "tangent", "object"), default="auto",
                   help="space of the normal map (default auto: tangent, an object-space-looking map refused; "
                        "object: converted to tangent space from the geometry)")
    p.add_argument("--bake-size", type=int_range(64, 16384), default=1024, metavar="PX",
                   help="texture size for vertex-colour bakes, 64-16384 (default 1024)")
    p.add_argument("--format", choices=("png", "exr"), default="png",
                   help="written maps: png (sRGB diffuse, 16-bit normal) or exr (linear float)")
    # "-y" after --front is a value, not an option: argparse treats strings matching this (private) pattern like
    # negative numbers, i.e. as values, when the parser has no option that looks like one (tests/test_scan_import)
    p._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[xyz]$")
    p.set_defaults(func=_import)
