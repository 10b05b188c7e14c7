"""Wavefront MTL reading (materials of an OBJ as scanning services and DCC tools export them) and texture paths.

Statements used: ``newmtl``, ``Kd``, ``Ks``, ``Pr``, ``map_Kd``, ``map_Ks``, ``map_Pr``, ``norm``, ``map_Bump``
/ ``bump`` / ``map_bump``. Texture statements take options before the file name (the file name may contain
spaces): ``-bm mult`` (bump/normal strength), ``-o``/``-s``/``-t`` (offset, scale, turbulence: 1 to 3 numbers),
``-mm base gain``, ``-clamp``, ``-blendu``, ``-blendv``, ``-cc``, ``-boost``, ``-texres``, ``-imfchan``, ``-type``.
An option not in that list is an error naming the line. Other statements (``Ka``, ``Ns``, ``d``, ``illum``,
``map_d``, ...) are reported as ignored. Texture paths may be relative to the MTL's folder, absolute, or written
with backslashes; a path that exists only with different letter case is an error that names both spellings.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from renderers.exchange import ScanFormatError
from renderers.exchange.obj import read_obj
from renderers.exchange.source import MapSource, MaterialSource, SourceMesh, file_texture

log = logging.getLogger(__name__)

# texture statement → map kind of the scan format
MAP_STATEMENTS = {
    "map_kd": "diffuse",
    "map_ks": "specular",
    "map_pr": "roughness",
    "norm": "normal",
    "map_bump": "normal",
    "bump": "normal",
}
# option → (min, max) number of arguments
MAP_OPTIONS = {
    "-bm": (1, 1), "-o": (1, 3), "-s": (1, 3), "-t": (1, 3), "-mm": (2, 2), "-clamp": (1, 1), "-blendu": (1, 1),
    "-blendv": (1, 1), "-cc": (1, 1), "-boost": (1, 1), "-texres": (1, 1), "-imfchan": (1, 1), "-type": (1, 1),
}
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
_WINDOWS_ABS = re.compile(r"^[A-Za-z]:/")


@dataclass(frozen=True)
class TextureRef:
    """One texture statement: the resolved file, the text as written, its options and where it was written."""

    path: Path
    written: str
    statement: str
    options: dict[str, tuple[str, ...]]
    where: str  # "<mtl file>:<line>"
    note: str = ""  # how the path was resolved when it was not taken as written


@dataclass(frozen=True)
class MtlMaterial:
    """A material: linear constants (``kd``, ``ks`` RGB; ``pr`` roughness) and its texture maps by kind."""

    name: str
    kd: tuple[float, float, float] | None = None
    ks: tuple[float, float, float] | None = None
    pr: float | None = None
    maps: dict[str, TextureRef] = field(default_factory=dict)


@dataclass(frozen=True)
class MtlFile:
    path: Path
    materials: dict[str, MtlMaterial]
    ignored: tuple[str, ...]  # statements read but not used (reported in the import record)


def resolve_texture(written: str, mtl_path: Path, where: str, statement: str, beside: str = "the MTL",
                    named_in: str = "the MTL") -> tuple[Path, str]:
    """The texture file a statement names: (path, note). Backslashes become slashes; a relative name is looked up
    beside ``mtl_path`` (the file that names it: ``beside`` in words); an absolute one that does not exist falls back
    to its file name there (noted). Raises ScanFormatError for a missing file (and names the other spelling for a
    letter-case mismatch), the fix worded for where the name is written (``named_in``)."""
    text = written.strip().strip('"').replace("\\", "/")
    base = mtl_path.parent
    candidates: list[tuple[Path, str]] = []
    if text.startswith("/") or _WINDOWS_ABS.match(text):
        candidates.append((Path(text), ""))
        candidates.append((base / Path(text).name, f"absolute path {written!r} not found; used {Path(text).name} "
                                                    f"beside {beside}"))
    else:
        candidates.append((base / text, "" if text == written.strip() else f"{written!r} read as {text!r}"))
    for cand, note in candidates:
        if cand.is_file():
            return cand, note
    for cand, _ in candidates:  # a name that exists with other letter case: say so (file systems differ)
        parent = cand.parent
        if parent.is_dir():
            other = [p for p in parent.iterdir() if p.name.lower() == cand.name.lower() and p.name != cand.name]
            if other:
                raise ScanFormatError(
                    f"{where}: {statement} texture {cand.name!r} not found but {other[0].name!r} exists (names "
                    f"differ in letter case); write {other[0].name} in {named_in} or rename the file")
    raise ScanFormatError(
        f"{where}: {statement} texture {written.strip()!r} not found (looked for {candidates[0][0]}); "
        f"put the texture there or fix the path in {named_in}")


def _parse_map(tokens: list[str], where: str, statement: str) -> tuple[dict[str, tuple[str, ...]], str]:
    options: dict[str, tuple[str, ...]] = {}
    i = 0
    while i < len(tokens) and tokens[i].startswith("-") and not _NUMBER.match(tokens[i]):
        opt = tokens[i].lower()
        if opt not in MAP_OPTIONS:
            raise ScanFormatError(
                f"{where}: unknown option {tokens[i]!r} in {statement}; remove it (known: {' '.join(MAP_OPTIONS)})")
        lo, hi = MAP_OPTIONS[opt]
        args: list[str] = []
        j = i + 1
        while j < len(tokens) and len(args) < hi and (len(args) < lo or _NUMBER.match(tokens[j])):
            args.append(tokens[j])
            j += 1
        if len(args) < lo or j >= len(tokens):
            raise ScanFormatError(f"{where}: {statement} option {opt} needs {lo} value(s) and a file name after it; "
                                  "fix the statement")
        options[opt] = tuple(args)
        i = j
    name = " ".join(tokens[i:])
    if not name:
        raise ScanFormatError(f"{where}: {statement} has no file name; give the texture file")
    return options, name


def _floats(tokens: list[str], where: str, n: int) -> tuple[float, ...]:
    try:
        vals = [float(t) for t in tokens[:n]]
    except ValueError as exc:
        raise ScanFormatError(f"{where}: expected {n} number(s), got {' '.join(tokens)!r}; fix the value") from exc
    if len(vals) == 1 and n == 3:  # "Kd 0.5" means grey
        vals = vals * 3
    if len(vals) != n:
        raise ScanFormatError(f"{where}: expected {n} number(s), got {' '.join(tokens)!r}; fix the value")
    return tuple(vals)


def read_mtl(path: str | Path) -> MtlFile:
    """Parse an MTL file into its materials; texture files are resolved (and must exist)."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise ScanFormatError(f"{p}: cannot read the material file ({exc}); check the mtllib name in the OBJ") from exc
    materials: dict[str, dict] = {}
    current: dict | None = None
    ignored: set[str] = set()
    for lineno, raw in enumerate(lines, start=1):
        tokens = raw.strip().split()
        if not tokens or tokens[0].startswith("#"):
            continue
        key, rest = tokens[0].lower(), tokens[1:]
        where = f"{p}:{lineno}"
        if key == "newmtl":
            name = " ".join(rest)
            current = materials.setdefault(name, {"name": name, "maps": {}})
            continue
        if current is None:
            raise ScanFormatError(f"{where}: {tokens[0]} before any newmtl; start the file with 'newmtl NAME'")
        if key == "kd":
            current["kd"] = _floats(rest, where, 3)
        elif key == "ks":
            current["ks"] = _floats(rest, where, 3)
        elif key == "pr":
            current["pr"] = _floats(rest, where, 1)[0]
        elif key in MAP_STATEMENTS:
            kind = MAP_STATEMENTS[key]
            options, written = _parse_map(rest, where, tokens[0])
            if kind in current["maps"]:
                raise ScanFormatError(f"{where}: material {current['name']!r} has a second {kind} map "
                                      f"({current['maps'][kind].statement} and {tokens[0]}); keep one")
            resolved, note = resolve_texture(written, p, where, tokens[0])
            current["maps"][kind] = TextureRef(resolved, written, tokens[0], options, where, note)
        else:
            ignored.add(tokens[0])
    mats = {name: MtlMaterial(name=m["name"], kd=m.get("kd"), ks=m.get("ks"), pr=m.get("pr"), maps=m["maps"])
            for name, m in materials.items()}
    return MtlFile(path=p, materials=mats, ignored=tuple(sorted(ignored)))


def obj_material_refs(path: str | Path) -> tuple[list[str], list[tuple[str, int]], bool]:
    """The ``mtllib`` file names, per ``f`` line in file order the ``usemtl`` name in force (``""`` before any)
    with the line's corner count (so polygons map onto ``read_obj``'s fan triangles), and whether ``vn`` lines
    exist."""
    libs: list[str] = []
    per_face: list[tuple[str, int]] = []
    current = ""
    has_vn = False
    with open(path, encoding="utf-8", errors="replace") as fh:
        for raw in fh:
            head = raw[:7]
            if head.startswith(("f ", "f\t")):
                per_face.append((current, len(raw.split()) - 1))
            elif head.startswith("vn"):
                has_vn = True
            elif head.startswith("usemtl"):
                current = raw[6:].strip()
            elif head.startswith("mtllib"):
                libs.append(raw[6:].strip())
    return libs, per_face, has_vn


def read_obj_source(path: Path) -> SourceMesh:
    """OBJ + MTL with UVs (an OBJ without ``vt`` lines goes to :func:`read_vertex_colour_source`)."""
    obj = read_obj(path)
    libs, per_face, has_vn = obj_material_refs(path)
    names: list[str] = []
    materials: list[MaterialSource] = []
    files = [path]
    notes = []
    if has_vn:
        notes.append("vertex normals (vn) ignored: the format recomputes them from the geometry")
    mtl_materials: dict[str, Any] = {}
    for lib in libs:
        mtl_path = path.parent / lib.replace("\\", "/")
        if not mtl_path.is_file():
            raise ScanFormatError(f"{path}: mtllib {lib!r} not found beside the OBJ; put {Path(lib).name} there "
                                  "or fix the mtllib line")
        mtl = read_mtl(mtl_path)
        files.append(mtl_path)
        if mtl.ignored:
            notes.append(f"{mtl_path.name}: statements ignored: {' '.join(mtl.ignored)}")
        mtl_materials.update(mtl.materials)
    used = list(dict.fromkeys(name for name, _ in per_face))
    for name in used:
        m = mtl_materials.get(name)
        if m is None:
            if name:
                notes.append(f"usemtl {name!r} has no definition in the MTL: defaults")
            materials.append(MaterialSource(name=name or "(none)"))
            names.append(name)
            continue
        maps: dict[str, MapSource] = {}
        for kind, ref in m.maps.items():
            opts = dict(ref.options)
            map_notes = [ref.note] if ref.note else []
            scale = 1.0
            channel = None
            for opt, vals in opts.items():
                if opt == "-bm":
                    if kind != "normal":
                        raise ScanFormatError(f"{ref.where}: -bm applies to bump/normal maps, not {ref.statement}; "
                                              "remove it")
                    scale = float(vals[0])
                elif opt in ("-o", "-s"):
                    default = 0.0 if opt == "-o" else 1.0
                    if any(float(v) != default for v in vals):
                        raise ScanFormatError(
                            f"{ref.where}: {ref.statement} {opt} {' '.join(vals)} moves the texture on the UVs; "
                            "bake the offset/scale into the UVs and remove the option")
                elif opt == "-mm":
                    if (float(vals[0]), float(vals[1])) != (0.0, 1.0):
                        raise ScanFormatError(f"{ref.where}: {ref.statement} -mm {' '.join(vals)} remaps the values; "
                                              "bake it into the texture and remove the option")
                elif opt == "-imfchan":
                    channel = "rgbmlz".find(vals[0].lower())
                    if channel < 0 or channel > 2:
                        raise ScanFormatError(f"{ref.where}: -imfchan {vals[0]} is not r, g or b; give r, g or b")
                else:
                    map_notes.append(f"{ref.statement} option {opt} {' '.join(vals)} ignored (no effect on values)")
            maps[kind] = MapSource(label=os.path.relpath(ref.path, path.parent), load=file_texture(ref.path),
                                   key=str(ref.path.resolve()), channel=channel, scale=scale, notes=tuple(map_notes))
            if ref.path not in files:
                files.append(ref.path)
        if m.ks is not None and "specular" not in maps:
            notes.append(f"material {name!r}: Ks {m.ks} ignored (a Phong constant, not the format's F0 scale)")
        if m.kd is not None and "diffuse" in maps:
            notes.append(f"material {name!r}: Kd ignored (map_Kd gives the colour)")
        materials.append(MaterialSource(name=name, maps=maps, diffuse_constant=m.kd if "diffuse" not in maps else None,
                                        roughness_constant=m.pr))
        names.append(name)
    index = {n: i for i, n in enumerate(names)}
    poly_mat = np.array([index[n] for n, _ in per_face], np.int64)
    n_tri = np.array([max(c - 2, 0) for _, c in per_face], np.int64)
    face_material = np.repeat(poly_mat, n_tri)
    if face_material.shape[0] != obj.face_v.shape[0]:  # continuation lines or odd records: one material
        log.warning("%s: could not map usemtl onto faces; treating all faces as one material", path)
        face_material = np.zeros(obj.face_v.shape[0], np.int64)
        materials = materials[:1] or [MaterialSource(name="(none)")]
    return SourceMesh(format="obj+mtl", path=path, positions=obj.positions, texcoords=obj.texcoords,
                      face_v=obj.face_v, face_vt=obj.face_vt, face_material=face_material,
                      materials=tuple(materials), files=tuple(files), notes=tuple(notes))

