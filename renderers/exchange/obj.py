"""Wavefront OBJ reading (``v``, ``vt``, ``f``; fan triangulation, relative indices) and writing."""

from __future__ import annotations

import io
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manifests import atomic_write
from renderers.exchange import ScanFormatError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ObjMesh:
    """Raw OBJ content after fan triangulation (no seam split yet).

    ``positions`` (N, 3) float64; ``texcoords`` (T, 2) float64; ``face_v`` / ``face_vt`` (F, 3) int64,
    0-based indices into positions / texcoords.
    """

    positions: np.ndarray
    texcoords: np.ndarray
    face_v: np.ndarray
    face_vt: np.ndarray


_TWO_SLASHES = re.compile(r"/[^\s/]*/")  # a corner with (at least) two slashes
_THREE_SLASHES = re.compile(r"/[^\s/]*/[^\s/]*/")


def _corner_error(p: Path, lineno: int, corner: str) -> ScanFormatError:
    return ScanFormatError(
        f"{p}:{lineno}: face corner {corner!r} has no texture coordinate; the mesh needs UVs "
        "(export with UVs, or unwrap it, e.g. with xatlas)"
    )


def _parse_faces(p: Path, faces: list[tuple[str, int, int, int]]) -> tuple[np.ndarray, np.ndarray, int]:
    """Face records → fan-triangulated (face_v, face_vt) (F, 3) int64, 0-based (invalid indices < 0).

    Fast path: every corner is ``v/vt`` or every corner is ``v/vt/vn`` (parsed with numpy); otherwise (mixed
    forms, or an error to locate) corner by corner.
    """
    if not faces:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64), 0
    n_corner = np.fromiter((len(f[0].split()) for f in faces), dtype=np.int64, count=len(faces))
    short = np.flatnonzero(n_corner < 3)
    if short.size:
        f = faces[int(short[0])]
        raise ScanFormatError(
            f"{p}:{f[1]}: face with {int(n_corner[short[0]])} corner(s) cannot be triangulated; "
            "remove it or give it at least 3 vertices"
        )
    joined = " ".join(f[0] for f in faces)
    total = int(n_corner.sum())
    n_slash = joined.count("/")
    k = n_slash // total if n_slash % total == 0 else 0
    parsed = None
    if k in (1, 2) and "//" not in joined:
        try:
            nums = np.array(joined.replace("/", " ").split(), dtype=np.int64)
        except ValueError:
            nums = None
        if nums is not None and nums.size == total * (k + 1):
            parsed = nums.reshape(total, k + 1)[:, :2]
            # every corner must have exactly k slashes: the totals match, so it suffices that none has k + 1
            if (_TWO_SLASHES if k == 1 else _THREE_SLASHES).search(joined):
                parsed = None
    if parsed is None:  # slow path: corner by corner, with precise errors
        rows: list[tuple[int, int]] = []
        for rest, lineno, _, _ in faces:
            for c in rest.split():
                parts = c.split("/")
                if len(parts) < 2 or not parts[1]:
                    raise _corner_error(p, lineno, c)
                try:
                    rows.append((int(parts[0]), int(parts[1])))
                except ValueError as exc:
                    raise ScanFormatError(f"{p}:{lineno}: bad face index {c!r}") from exc
        parsed = np.array(rows, dtype=np.int64)
    line_of_corner = np.repeat(np.arange(len(faces)), n_corner)
    seen = np.array([(f[2], f[3]) for f in faces], dtype=np.int64)[line_of_corner]
    invalid = -(10**12)
    idx = np.where(parsed > 0, parsed - 1, np.where(parsed < 0, seen + parsed, invalid))  # OBJ: 1-based, -1 = last
    # fan triangulation: polygon with corners c0..c(n-1) → (c0, ck, ck+1), k = 1..n-2
    start = np.concatenate([[0], np.cumsum(n_corner)[:-1]])
    n_tri = n_corner - 2
    tri_line = np.repeat(np.arange(len(faces)), n_tri)
    k_in = np.arange(int(n_tri.sum())) - np.repeat(np.concatenate([[0], np.cumsum(n_tri)[:-1]]), n_tri) + 1
    c0 = start[tri_line]
    corners = np.stack([c0, c0 + k_in, c0 + k_in + 1], axis=1)
    return idx[corners, 0], idx[corners, 1], len(faces)


_Read = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]  # positions, texcoords, face_v, face_vt, #polygons


def _read_obj_fast(p: Path, text: str, lines: list[str]) -> _Read | None:
    """Vectorised reading of the common case (plain ``v x y z``, ``vt u v``, positive face indices); None when
    the file needs the line-by-line reader (which also locates errors by line number)."""
    v = [ln[2:] for ln in lines if ln[:2] == "v "]
    vt = [ln[3:] for ln in lines if ln[:3] == "vt "]
    f = [ln[2:] for ln in lines if ln[:2] == "f "]
    if any(ln[:1] == " " for ln in lines) or "v" in lines or _has_other_space(text):
        return None
    try:
        positions = np.array(" ".join(v).split(), dtype=np.float64)
        texcoords = np.array(" ".join(vt).split(), dtype=np.float64)
    except ValueError:
        return None
    if positions.size != 3 * len(v) or texcoords.size != 2 * len(vt) or any("-" in r for r in f):
        return None
    try:
        fv, fvt, n_poly = _parse_faces(p, [(r, 0, 0, 0) for r in f])
    except ScanFormatError:
        return None
    return positions.reshape(-1, 3), texcoords.reshape(-1, 2), fv, fvt, n_poly


def _read_obj_slow(p: Path, lines: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Line-by-line reader: extra columns (vertex colours, vt w), relative indices, precise error lines."""
    pos: list[list[str]] = []
    tex: list[list[str]] = []
    faces: list[tuple[str, int, int, int]] = []  # (corners, line number, #v and #vt seen before the line)
    for lineno, raw in enumerate(lines, start=1):
        fields = raw.split(None, 1)
        if not fields or fields[0][0] == "#":
            continue
        tag, rest = fields[0], fields[1] if len(fields) > 1 else ""
        if tag == "v":
            vals = rest.split()
            if len(vals) < 3:
                raise ScanFormatError(f"{p}:{lineno}: vertex needs 3 coordinates, got {raw!r}")
            pos.append(vals[:3])
        elif tag == "vt":
            vals = rest.split()
            if len(vals) < 2:
                raise ScanFormatError(f"{p}:{lineno}: texture coordinate needs u and v, got {raw!r}")
            tex.append(vals[:2])
        elif tag == "f":
            faces.append((rest, lineno, len(pos), len(tex)))
    fv, fvt, n_poly = _parse_faces(p, faces)
    try:
        positions = np.array(pos, dtype=np.float64).reshape(-1, 3)
        texcoords = np.array(tex, dtype=np.float64).reshape(-1, 2)
    except ValueError as exc:
        raise ScanFormatError(f"{p}: a 'v' or 'vt' line holds a non-number ({exc})") from exc
    return positions, texcoords, fv, fvt, n_poly


def _open_text(p: Path) -> io.TextIOWrapper:
    """The OBJ as text: UTF-8 (a leading byte-order mark dropped, undecodable bytes replaced), universal newlines
    (``\\r\\n`` and a lone ``\\r`` read as ``\\n``)."""
    return open(p, encoding="utf-8-sig", errors="replace")  # noqa: SIM115 (the callers close it)


def _lines(text: str) -> list[str]:
    """OBJ text → its logical lines: a backslash before a newline continues the line, tabs are spaces, and the
    line boundaries are :meth:`str.splitlines`'s (``\\f``, ``\\v``, ``\\x1c``-``\\x1e``, ``\\x85``, U+2028/9 too)."""
    return text.replace("\\\n", " ").replace("\t", " ").splitlines()


# whitespace (str.isspace) that is neither a line boundary, a tab nor a space: the fast reader's "v " test would
# miss a ``v`` record separated by one of these, the line-by-line reader (str.split) does not
_OTHER_SPACE = "\x1f\xa0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006\u2007\u2008\u2009\u200a\u202f\u205f\u3000"
# the line boundaries of str.splitlines besides \n (\r is \n already: universal newlines)
_OTHER_BOUNDARY = "\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"


def _has_any(text: str, chars: str) -> bool:
    """Whether ``text`` holds one of ``chars`` (only their ASCII ones are looked for in an ASCII text)."""
    return any(c in text for c in chars if c < "\x80" or not text.isascii())


def _has_other_space(text: str) -> bool:
    return _has_any(text, _OTHER_SPACE)


# a logical line (joined with "\n") whose first whitespace-separated field is "v": the line-by-line reader's test
_V_RECORD = re.compile(r"^[^\S\n]*v(?:[^\S\n]|$)", re.MULTILINE)
_COUNT_CHUNK_CHARS = 1 << 22


def _count_v_records(text: str) -> int:
    """The ``v`` records among whole lines ``text`` (its backslash-newlines joined already)."""
    text = text.replace("\t", " ")
    if _has_any(text, _OTHER_BOUNDARY):  # lines cut at more than \n: rejoin them with \n
        return len(_V_RECORD.findall("\n".join(text.splitlines())))
    t = "\n" + text
    if "\n " in t or "\nv\n" in t or t.endswith("\nv") or _has_other_space(text):
        return len(_V_RECORD.findall(text))
    return t.count("\nv ")  # the common file: every v record is a line starting "v "


def count_obj_vertices(path: str | Path, stop_above: int | None = None) -> int:
    """The number of ``v`` records of an OBJ (the index range of ``landmarks68``), the count :func:`read_obj`
    reads (same decoding, line continuation and line boundaries), without parsing the numbers.

    ``stop_above``: stop reading once the count exceeds it (the OBJ's ``v`` lines usually come first, so a
    start-up check of indices ``<= stop_above`` need not read the faces); the count returned is then
    ``stop_above + 1`` or more, a lower bound. Without it (or when the file has no more), the exact count.
    """
    p = Path(path)
    n = 0
    carry = ""
    try:
        with _open_text(p) as fh:
            while True:
                chunk = fh.read(_COUNT_CHUNK_CHARS)
                text = (carry + chunk).replace("\\\n", " ")
                cut = len(text)
                if chunk:  # the last line may continue in the next chunk (a backslash-newline across the cut)
                    if _has_any(text, _OTHER_BOUNDARY):
                        pieces = text.splitlines(keepends=True)
                        cut -= len(pieces[-1]) if pieces else 0
                    else:
                        cut = text.rfind("\n") + 1
                carry = text[cut:]
                n += _count_v_records(text[:cut])
                if not chunk or (stop_above is not None and n > stop_above):
                    return n
    except OSError as exc:
        raise ScanFormatError(f"{p}: cannot read the mesh ({exc})") from exc


def read_obj(path: str | Path) -> ObjMesh:
    """Parse a Wavefront OBJ (``v``, ``vt``, ``f`` with ``v/vt`` or ``v/vt/vn``; other records ignored).

    Polygons are fan-triangulated; negative (relative) indices are supported. Every face corner must carry a
    texture coordinate. Raises :class:`ScanFormatError` naming the file, the line and the fix.
    """
    p = Path(path)
    try:
        with _open_text(p) as fh:
            text = fh.read()
    except OSError as exc:
        raise ScanFormatError(f"{p}: cannot read the mesh ({exc})") from exc
    lines = _lines(text)
    fast = _read_obj_fast(p, text, lines)
    if fast is not None:
        positions, texcoords, fv, fvt, n_poly = fast
    else:
        positions, texcoords, fv, fvt, n_poly = _read_obj_slow(p, lines)
    if not positions.size:
        raise ScanFormatError(f"{p}: no vertices ('v' lines); is this an OBJ mesh?")
    if not fv.size:
        raise ScanFormatError(f"{p}: no faces ('f' lines); export the mesh with its triangles")
    if not texcoords.size:
        raise ScanFormatError(f"{p}: no texture coordinates ('vt' lines); the mesh needs UVs (e.g. unwrap with xatlas)")
    if not np.all(np.isfinite(positions)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(positions), axis=1))[0])
        raise ScanFormatError(f"{p}: vertex {bad} (0-based) is NaN or infinite; repair or re-export the mesh")
    if not np.all(np.isfinite(texcoords)):
        raise ScanFormatError(f"{p}: a texture coordinate is NaN or infinite; re-export the UVs")
    face_v, face_vt = fv, fvt
    if face_v.min() < 0 or face_v.max() >= positions.shape[0]:
        raise ScanFormatError(
            f"{p}: a face refers to a vertex index outside 1..{positions.shape[0]}; is the file truncated?"
        )
    if face_vt.min() < 0 or face_vt.max() >= texcoords.shape[0]:
        raise ScanFormatError(f"{p}: a face refers to a texture coordinate outside 1..{texcoords.shape[0]}")
    if face_v.shape[0] != n_poly:
        log.info("%s: fan-triangulated %d polygons into %d triangles", p, n_poly, face_v.shape[0])
    return ObjMesh(positions=positions, texcoords=texcoords, face_v=face_v, face_vt=face_vt)


def _format_rows(row: str, arr: np.ndarray) -> str:
    """``row`` is a %-template for one row of ``arr`` (N, K), ending in a newline."""
    if arr.size == 0:
        return ""
    return (row * arr.shape[0]) % tuple(arr.ravel().tolist())


def write_obj(path: str | Path, positions: np.ndarray, texcoords: np.ndarray, face_v: np.ndarray,
              face_vt: np.ndarray, header: str = "") -> str:
    """Write a triangle OBJ with ``v`` and ``vt`` (9 significant digits); returns the sha256."""
    parts = [f"# {line}\n" for line in header.splitlines()]
    parts.append(_format_rows("v %.9g %.9g %.9g\n", np.asarray(positions, np.float64)))
    parts.append(_format_rows("vt %.9g %.9g\n", np.asarray(texcoords, np.float64)))
    corners = np.stack([np.asarray(face_v) + 1, np.asarray(face_vt) + 1], axis=-1).reshape(-1, 6)
    parts.append(_format_rows("f %d/%d %d/%d %d/%d\n", corners.astype(np.int64)))
    return atomic_write(path, "".join(parts))
