"""Per-subject calibration: Agisoft Metashape camera XML → OpenCV cameras; optional colour matrix.

Metashape stores per sensor ``f`` (px), ``cx``, ``cy`` (offsets of the principal point from the image
centre, px), ``b1`` (affinity), ``b2`` (skew), ``k1..k3``, ``p1``, ``p2``; per camera a 4x4 camera-to-chunk
``transform`` whose axes are already x right, y down, z forward (as OpenCV); optionally a chunk
``<transform>`` (rotation, translation, scale) to the world. Conversion:

    K = [[f + b1, b2, W/2 + cx], [0, f, H/2 + cy], [0, 0, 1]]
    dist (OpenCV order k1, k2, p1, p2, k3) = (k1, k2, P2, P1, k3)   # Metashape's P1/P2 are swapped
    world_to_camera = inverse(chunk_to_world · camera_transform)    # scale folded into the translation

Colour: ``rgb' = M · (rgb - black)`` with an optional 3x3 ``M`` and per-channel black level, in the official
``colorcalib.mat`` form (text 4x4 ``[[M, black], [0 0 0 1]]``) or JSON ``{"matrix": [[...]]*3, "black_level": b}``.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from manifests import atomic_write


class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class OpenCvCamera:
    """``K`` (3x3 px), ``dist`` (k1, k2, p1, p2, k3), ``world_to_camera`` (4x4, metres of the chunk/world)."""

    label: str
    K: np.ndarray
    dist: np.ndarray
    world_to_camera: np.ndarray
    width_px: int
    height_px: int


def _f(node: ET.Element | None, tag: str, default: float = 0.0) -> float:
    if node is None:
        return default
    child = node.find(tag)
    return float(child.text) if child is not None and child.text else default


def _chunk_to_world(chunk: ET.Element) -> np.ndarray:
    t = chunk.find("transform")
    m = np.eye(4)
    if t is None:
        return m
    rot, tr, sc = t.find("rotation"), t.find("translation"), t.find("scale")
    s = float(sc.text) if sc is not None and sc.text else 1.0
    if rot is not None and rot.text:
        m[:3, :3] = np.array(rot.text.split(), dtype=np.float64).reshape(3, 3) * s
    else:
        m[:3, :3] *= s
    if tr is not None and tr.text:
        m[:3, 3] = np.array(tr.text.split(), dtype=np.float64)
    return m


def parse_metashape_xml(text: str, source: str = "calibration") -> dict[str, OpenCvCamera]:
    """Cameras by label from a Metashape XML document (pure; no I/O)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise CalibrationError(f"{source}: not valid XML ({exc})") from exc
    chunk = root.find("chunk") if root.tag == "document" else (root if root.tag == "chunk" else None)
    if chunk is None:
        raise CalibrationError(f"{source}: no <chunk> element; is this a Metashape camera export?")
    to_world = _chunk_to_world(chunk)
    sensors = {}
    for s in chunk.iter("sensor"):
        cal = s.find("calibration")
        res = cal.find("resolution") if cal is not None else None
        if res is None:
            res = s.find("resolution")
        if res is None:
            raise CalibrationError(f"{source}: sensor {s.get('id')} has no <resolution>")
        w, h = int(res.get("width")), int(res.get("height"))
        f = _f(cal, "f")
        if f <= 0:
            raise CalibrationError(f"{source}: sensor {s.get('id')} has no focal length <f>")
        K = np.array([[f + _f(cal, "b1"), _f(cal, "b2"), w / 2 + _f(cal, "cx")], [0, f, h / 2 + _f(cal, "cy")], [0, 0, 1]])
        dist = np.array([_f(cal, "k1"), _f(cal, "k2"), _f(cal, "p2"), _f(cal, "p1"), _f(cal, "k3")])
        sensors[s.get("id")] = (K, dist, w, h)
    cams = {}
    for c in chunk.iter("camera"):
        t = c.find("transform")
        if t is None or not t.text:
            continue  # unaligned camera
        sid = c.get("sensor_id")
        if sid not in sensors:
            raise CalibrationError(f"{source}: camera {c.get('label')} refers to unknown sensor {sid}")
        c2chunk = np.array(t.text.split(), dtype=np.float64).reshape(4, 4)
        c2w = to_world @ c2chunk
        # Remove the chunk scale from the rotation so world_to_camera is rigid (scale goes into translation).
        scale = np.cbrt(abs(np.linalg.det(c2w[:3, :3])))
        rigid = np.eye(4)
        rigid[:3, :3] = c2w[:3, :3] / scale
        rigid[:3, 3] = c2w[:3, 3]
        K, dist, w, h = sensors[sid]
        label = c.get("label") or c.get("id")
        cams[label] = OpenCvCamera(label, K, dist, np.linalg.inv(rigid), w, h)
    if not cams:
        raise CalibrationError(f"{source}: no aligned camera (<camera> with <transform>)")
    return cams


def load_metashape_xml(path: str | os.PathLike[str]) -> dict[str, OpenCvCamera]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such calibration file")
    return parse_metashape_xml(p.read_text(), str(p))


def write_metashape_xml(path: str | os.PathLike[str], cameras) -> str:
    """Write cameras with ``K``, ``world_to_camera``, ``width_px``, ``height_px`` (``name``/``label``) as Metashape XML."""
    doc = ET.Element("document", version="1.4.0")
    chunk = ET.SubElement(doc, "chunk", label="Chunk 1", enabled="true")
    sensors = ET.SubElement(chunk, "sensors")
    cams = ET.SubElement(chunk, "cameras")
    for i, cam in enumerate(cameras):
        s = ET.SubElement(sensors, "sensor", id=str(i), label=f"sensor{i}", type="frame")
        ET.SubElement(s, "resolution", width=str(cam.width_px), height=str(cam.height_px))
        cal = ET.SubElement(s, "calibration", type="frame", **{"class": "adjusted"})
        ET.SubElement(cal, "resolution", width=str(cam.width_px), height=str(cam.height_px))
        K = np.asarray(cam.K)
        for tag, val in (("f", K[1, 1]), ("cx", K[0, 2] - cam.width_px / 2), ("cy", K[1, 2] - cam.height_px / 2),
                         ("b1", K[0, 0] - K[1, 1]), ("b2", K[0, 1])):
            ET.SubElement(cal, tag).text = repr(float(val))
        label = getattr(cam, "name", None) or cam.label
        c = ET.SubElement(cams, "camera", id=str(i), sensor_id=str(i), label=label)
        ET.SubElement(c, "transform").text = " ".join(repr(float(x)) for x in np.linalg.inv(cam.world_to_camera).ravel())
    return atomic_write(path, ET.tostring(doc, encoding="unicode"))


@dataclass(frozen=True)
class ColourCalibration:
    """``rgb' = M · (rgb - black)``: ``matrix`` ``(3, 3)``, ``black`` ``(3,)`` per channel (same units as rgb)."""

    matrix: np.ndarray
    black: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str | None = None

    def apply(self, rgb: np.ndarray) -> np.ndarray:
        """``(..., 3)`` → ``(..., 3)`` float32: ``M · (rgb - black)``."""
        x = np.asarray(rgb, dtype=np.float32) - np.asarray(self.black, dtype=np.float32)
        return (x @ np.asarray(self.matrix, dtype=np.float32).T).astype(np.float32)

    def invert(self, rgb: np.ndarray) -> np.ndarray:
        """The inverse map, ``M^-1 rgb' + black`` (float64): what a camera recorded before calibration."""
        x = np.asarray(rgb, dtype=np.float64)
        return x @ np.linalg.inv(np.asarray(self.matrix, dtype=np.float64)).T + np.asarray(self.black, dtype=np.float64)

    def to_official_text(self) -> str:
        """The official ``colorcalib.mat`` text form: a 4x4 matrix, ``[[M, black], [0 0 0 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.matrix
        m[:3, 3] = self.black
        return "\n".join(" ".join(repr(float(v)) for v in row) for row in m) + "\n"

    def to_json(self) -> dict:
        return {"matrix": np.asarray(self.matrix).tolist(), "black_level": np.asarray(self.black).tolist(),
                "source": self.source}


def parse_colour_matrix(m: np.ndarray, source: str) -> ColourCalibration:
    """A 4x4 (or 3x4) ``[[M, black], [0 0 0 1]]`` array → :class:`ColourCalibration` (pure)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(m)):
        raise CalibrationError(f"{source}: expected a 4x4 colour matrix [[M, black], [0 0 0 1]] (or its 3x4 top), got shape {m.shape}")
    if m.shape == (4, 4) and not np.allclose(m[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{source}: the last row of a 4x4 colour matrix must be 0 0 0 1, got {m[3].tolist()}")
    if abs(np.linalg.det(m[:3, :3])) < 1e-9:
        raise CalibrationError(f"{source}: the 3x3 colour matrix is singular")
    return ColourCalibration(m[:3, :3].copy(), m[:3, 3].copy(), source)


def load_colour_calibration(path: str | os.PathLike[str]) -> ColourCalibration:
    """Colour matrix with black level from ``path``.

    - the official ``colorcalib.mat``: whitespace-separated text, 4x4 ``[[M, black], [0 0 0 1]]`` (the official
      scripts read it with ``np.loadtxt``; the relighting script subtracts ``mat[:3, 3]`` and then applies
      ``mat[:3, :3]``);
    - a binary MATLAB file of that name holding one 4x4/3x4 numeric variable (read with ``scipy.io.loadmat``,
      which does not unpickle);
    - JSON ``{"matrix": 3x3, "black_level": b or [r, g, b]}``.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such colour calibration file (--colour-matrix)")
    raw = p.read_bytes()
    if raw.startswith(b"MATLAB"):
        from scipy.io import loadmat

        arrays = {k: v for k, v in loadmat(str(p)).items() if not k.startswith("__") and isinstance(v, np.ndarray)
                  and v.dtype.kind in "fiu" and v.shape in ((4, 4), (3, 4))}
        if len(arrays) != 1:
            raise CalibrationError(f"{p}: a MATLAB colour calibration must hold exactly one 4x4 or 3x4 numeric variable, has {sorted(arrays)}")
        return parse_colour_matrix(next(iter(arrays.values())), str(p))
    text = raw.decode("utf-8", errors="replace").strip()
    if text.startswith("{"):
        data = json.loads(text)
        unknown = set(data) - {"matrix", "black_level"}
        if unknown:
            raise CalibrationError(f"{p}: unknown keys {sorted(unknown)}; expected 'matrix' and optional 'black_level'")
        m = np.asarray(data.get("matrix"), dtype=np.float64)
        if m.shape != (3, 3):
            raise CalibrationError(f"{p}: 'matrix' must be 3x3, got shape {m.shape}")
        black = np.broadcast_to(np.asarray(data.get("black_level", 0.0), dtype=np.float64), (3,)).copy()
        return ColourCalibration(m, black, str(p))
    try:
        rows = [[float(v) for v in line.split()] for line in text.splitlines() if line.strip()]
        m = np.asarray(rows, dtype=np.float64)
    except ValueError as exc:
        raise CalibrationError(f"{p}: not a colour matrix (text 4x4, MATLAB or JSON): {exc}") from exc
    return parse_colour_matrix(m, str(p))


def write_colour_calibration(path: str | os.PathLike[str], colour: ColourCalibration) -> str:
    """Write the official text form (``colorcalib.mat``) atomically; returns its sha256."""
    return atomic_write(path, colour.to_official_text())
