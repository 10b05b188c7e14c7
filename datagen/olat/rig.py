"""Light rig geometry (pure math): positions → unit light directions in the world frame.

A rig is a set of light positions (millimetres, in the rig's own frame, not centred). A light's
direction is ``normalise(position - centre)``; the centre defaults to the least-squares sphere fit
of the positions. The rig frame maps to the world (docs/conventions.md: +Y up, face toward +Z) by a
stored 3x3 matrix ``rig_to_world`` (default identity: an environment rotation is sampled anyway).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np


def fit_sphere_center(positions_mm: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere through ``positions_mm`` ``(N, 3)``: returns ``(centre (3,), radius)`` in mm.

    Solves the linear problem ``|p|^2 = 2 p·c + (r^2 - |c|^2)`` (algebraic fit; exact for points on a sphere).
    """
    p = np.asarray(positions_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 4:
        raise ValueError(f"need at least 4 light positions of shape (N, 3), got {p.shape}")
    a = np.concatenate([2.0 * p, np.ones((p.shape[0], 1))], axis=1)
    b = (p * p).sum(axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = sol[:3]
    radius = math.sqrt(max(sol[3] + float(centre @ centre), 0.0))
    return centre, radius


@dataclass(frozen=True)
class LightRig:
    """Light positions and how to turn them into world directions.

    ``positions_mm`` ``(N, 3)`` float64 (rig frame), ``center_mm`` ``(3,)``, ``rig_to_world`` ``(3, 3)``
    (any invertible matrix; a reflection is allowed for rigs whose frame is left-handed).
    """

    positions_mm: np.ndarray
    center_mm: np.ndarray
    rig_to_world: np.ndarray = field(default_factory=lambda: np.eye(3))

    @classmethod
    def from_positions(
        cls,
        positions_mm: np.ndarray,
        center_mm: np.ndarray | None = None,
        rig_to_world: np.ndarray | None = None,
    ) -> LightRig:
        p = np.asarray(positions_mm, dtype=np.float64)
        c = fit_sphere_center(p)[0] if center_mm is None else np.asarray(center_mm, dtype=np.float64).reshape(3)
        m = np.eye(3) if rig_to_world is None else np.asarray(rig_to_world, dtype=np.float64)
        if m.shape != (3, 3) or abs(np.linalg.det(m)) < 1e-9:
            raise ValueError(f"rig_to_world must be an invertible 3x3 matrix, got {m.tolist()}")
        d = np.linalg.norm(p - c, axis=1)
        if np.any(d < 1e-9):
            raise ValueError("a light sits exactly at the rig centre; give another --center")
        return cls(p, c, m)

    @property
    def n_lights(self) -> int:
        return int(self.positions_mm.shape[0])

    @property
    def directions_rig(self) -> np.ndarray:
        """Unit directions from the centre toward each light, rig frame, ``(N, 3)`` float64."""
        v = self.positions_mm - self.center_mm
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    @property
    def directions_world(self) -> np.ndarray:
        """Unit directions toward each light in the world frame, ``(N, 3)`` float64."""
        v = self.directions_rig @ self.rig_to_world.T
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    def key(self) -> str:
        """Stable hash of the world directions (cache key for cell indices)."""
        return hashlib.sha256(np.ascontiguousarray(np.round(self.directions_world, 12)).tobytes()).hexdigest()[:16]

    def to_json(self) -> dict:
        return {"center_mm": self.center_mm.tolist(), "rig_to_world": self.rig_to_world.tolist()}


def fibonacci_dome(
    n_lights: int = 331,
    radius_mm: float = 1700.0,
    min_elevation_deg: float = -55.0,
    center_mm: tuple[float, float, float] = (600.0, 1550.0, 540.0),
) -> np.ndarray:
    """A dome of ``n_lights`` nearly evenly spaced lights (Fibonacci lattice) above ``min_elevation_deg``.

    Our own light geometry for synthetic subjects (resembling a FaceOLAT-like stage: most of the sphere
    except the floor, not centred at the origin). Returns positions in mm, ``(N, 3)``, rig frame = world
    (+Y up).
    """
    y_min = math.sin(math.radians(min_elevation_deg))
    k = np.arange(n_lights, dtype=np.float64) + 0.5
    y = 1.0 - (1.0 - y_min) * k / n_lights  # uniform in y = uniform in solid angle over the cap
    r = np.sqrt(np.clip(1.0 - y * y, 0.0, None))
    golden = math.pi * (3.0 - math.sqrt(5.0))
    phi = golden * k
    dirs = np.stack([r * np.sin(phi), y, -r * np.cos(phi)], axis=1)
    return dirs * radius_mm + np.asarray(center_mm, dtype=np.float64)
