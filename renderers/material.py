"""The shared material model: what both backends implement, texel for texel (pure numpy, no renderer).

BRDF at a surface point with shading normal n (after normal mapping)::

    f(wi, wo) = rho_d(uv) / pi  +  k_s(uv) * D_GGX(h; alpha) * G_Smith(wi, wo; alpha) / (4 |n.wi| |n.wo|)

- Diffuse: Lambertian with the diffuse albedo map ``rho_d`` (linear RGB, clipped to [0, 1]).
  Not Burley/Principled: Blender's Principled BSDF and Mitsuba's ``principled`` differ by 4-5 %.
- Specular: one isotropic GGX (Trowbridge-Reitz) lobe with Smith shadowing-masking, no
  multiple-scattering compensation (Cycles ``GGX``, not ``MULTI_GGX``). The two renderers may combine
  the two Smith terms differently (height-correlated vs separable); at r = 0.35 and skin's k_s the
  difference stays below the Monte Carlo noise of the consistency check. Roughness ``r = MaterialParams.specular_roughness`` (default 0.35),
  ``alpha = r**2`` in both renderers (Cycles' Glossy "Roughness" and Mitsuba's ``alpha``).
- Fresnel: **constant**, equal to the normal-incidence reflectance: ``k_s = specular_albedo(uv) *
  specular_f0`` (skin F0 = 0.028 by default). The specular albedo map is a relative specular intensity
  (1 = the material's F0; renderers/scan.py fills a missing map with 1). Schlick's grazing increase is
  omitted on purpose: Cycles' Glossy BSDF applies no Fresnel and Mitsuba's ``roughconductor`` with
  ``material="none"`` neither, so the colour texture carries the whole factor and both renderers compute
  the same number (the price: highlights at grazing angles are weaker than Schlick's would be).
- Normal mapping: tangent space, OpenGL (green = +v, the direction of increasing OBJ v), tangent along
  +u. ``normal_strength`` s is baked into the texture for both backends as
  ``n' = normalize(z + s (n - z))`` with z = (0, 0, 1), which is exactly Cycles' Normal Map "Strength".
  Limitation: mirrored UV charts (negative bitangent sign) are handled by Cycles (MikkTSpace) but not by
  Mitsuba, which builds the bitangent as n x t; scans with mirrored charts then differ on those charts.
- Renderer mapping (measured equal to Monte Carlo noise): Cycles ``Add(Diffuse(rho), Glossy GGX(r, k_s))``
  <-> Mitsuba ``twosided(normalmap(blendbsdf(0.5, diffuse(2 rho), roughconductor(none, ggx, alpha=r^2, 2 k_s))))``
  (``twosided`` because Cycles shades back faces too).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any, Callable, TypeVar

import numpy as np

from renderers.scan import MaterialParams, Scan

SKIN_F0 = 0.028  # Fresnel reflectance of skin (n ~ 1.4) at normal incidence

T = TypeVar("T")
_PER_OBJECT: dict[tuple[int, str], tuple[weakref.ref, Any]] = {}


def per_object(obj: object, tag: str, make: Callable[[], T]) -> T:
    """``make()`` computed once per live ``obj`` and ``tag`` in this process (freed with ``obj``).

    Scans are immutable (frozen dataclasses of arrays) but unhashable, so the cache is keyed by identity
    and a weak reference: a new :class:`Scan` object, e.g. after its files changed (the pair sources key
    their scan cache by path and file content), gets new entries. Used for the material textures and the
    backends' renderer-side texture objects, so a worker derives them once per scan, not once per pass.
    """
    key = (id(obj), tag)
    hit = _PER_OBJECT.get(key)
    if hit is not None and hit[0]() is obj:
        return hit[1]
    value = make()
    _PER_OBJECT[key] = (weakref.ref(obj, lambda _ref, k=key: _PER_OBJECT.pop(k, None)), value)
    return value


@dataclass(frozen=True)
class MaterialTextures:
    """Backend-ready textures (row 0 = top row of the image, i.e. OBJ v = 1), all float32 linear.

    - ``diffuse`` (H, W, 3) rho_d in [0, 1]
    - ``specular`` (H, W, 3) k_s >= 0 (Fresnel folded in)
    - ``normal_encoded`` (H, W, 3) 0.5 n + 0.5 with strength baked in, or None when the map is flat
    - ``skin_mask`` (H, W) in [0, 1]
    """

    diffuse: np.ndarray
    specular: np.ndarray
    normal_encoded: np.ndarray | None
    skin_mask: np.ndarray
    roughness: float

    @property
    def alpha(self) -> float:
        """GGX alpha = roughness squared (both renderers)."""
        return self.roughness**2


def specular_colour(specular_albedo: np.ndarray, params: MaterialParams) -> np.ndarray:
    """k_s = specular_albedo * specular_f0 (see the module docstring), float32 (H, W, 3)."""
    return (np.clip(np.asarray(specular_albedo, np.float32), 0.0, None) * np.float32(params.specular_f0)).astype(
        np.float32
    )


def smith_g1(cos_t: np.ndarray, a2: float | np.ndarray) -> np.ndarray:
    """Smith's GGX shadowing (or masking) term ``G1 = 2 / (1 + sqrt(1 + alpha² tan²θ))`` of the lobe above at
    ``cos_t = n·ω`` (clipped to [1e-4, 1]) for ``a2 = alpha²`` (one value or an array broadcasting with
    ``cos_t``); the separable ``G = G1(wi) G1(wo)``. Used by the denoiser's shading model
    (renderers/denoise.py) and the scan half's specular fits (nersemble_scan/specular.py, normal_detail.py)."""
    c = np.clip(cos_t, 1e-4, 1.0)
    return 2.0 / (1.0 + np.sqrt(1.0 + a2 * (1.0 - c * c) / (c * c)))


def ggx_d(cos_h: np.ndarray, a2: float | np.ndarray) -> np.ndarray:
    """The GGX (Trowbridge-Reitz) normal distribution ``D(h) = alpha² / (π (cos²θ_h (alpha² − 1) + 1)²)`` at
    ``cos_h = n·h`` for ``a2 = alpha²`` (one value or an array broadcasting with ``cos_h``; a Python float keeps
    float32 cosines float32). Used by :func:`ggx_lobe` and the denoiser's highlight (renderers/denoise.py)."""
    return a2 / (np.pi * (cos_h * cos_h * (a2 - 1.0) + 1.0) ** 2)


def ggx_lobe(cos_i: np.ndarray, cos_o: np.ndarray, cos_h: np.ndarray, roughness: float | np.ndarray) -> np.ndarray:
    """``D(h) G1(i) G1(o) / (4 cos_i cos_o)`` per unit k_s: the GGX lobe above (:func:`ggx_d` with alpha =
    roughness², separable Smith masking :func:`smith_g1`, no Fresnel growth; the cosines clipped at 1e-4),
    ``roughness`` one value or an array broadcasting with the cosines (a Python float keeps float32 cosines
    float32). Used by the scan half's light and specular fits (nersemble_scan/envfit.py, specular.py); the
    denoiser's highlight (renderers/denoise.py) shares its D and G1 but not the clipped 1/cos_i."""
    a2 = float(roughness) ** 4 if np.ndim(roughness) == 0 else np.asarray(roughness, np.float64) ** 4
    d = ggx_d(cos_h, a2)
    return d * smith_g1(cos_i, a2) * smith_g1(cos_o, a2) / (4.0 * np.maximum(cos_i, 1e-4) * np.maximum(cos_o, 1e-4))


def bake_normal_strength(normal_map: np.ndarray, strength: float) -> np.ndarray:
    """Tangent-space ``normal_map`` (H, W, 3) in [-1, 1] → unit normals with ``strength`` applied."""
    n = np.asarray(normal_map, np.float32)
    z = np.array([0.0, 0.0, 1.0], np.float32)
    out = z + np.float32(max(strength, 0.0)) * (n - z)
    norm = np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(norm > 1e-8, out / np.maximum(norm, 1e-8), z).astype(np.float32)


def is_flat(normal_map: np.ndarray, tol: float = 1e-4) -> bool:
    """True when every texel is (0, 0, 1): the backends then skip normal mapping entirely."""
    n = np.asarray(normal_map)
    return bool(np.all(np.abs(n[..., :2]) < tol) and np.all(n[..., 2] > 1 - tol))


def material_textures(scan: Scan) -> MaterialTextures:
    """The textures both backends bind, derived once per scan object (:func:`per_object`)."""
    return per_object(scan, "material_textures", lambda: _material_textures(scan))


def _material_textures(scan: Scan) -> MaterialTextures:
    params = scan.material
    normals = bake_normal_strength(scan.normal_map, params.normal_strength)
    return MaterialTextures(
        diffuse=np.clip(np.asarray(scan.diffuse_albedo, np.float32), 0.0, 1.0),
        specular=specular_colour(scan.specular_albedo, params),
        normal_encoded=None if is_flat(normals) else (0.5 * normals + 0.5).astype(np.float32),
        skin_mask=np.clip(np.asarray(scan.skin_mask, np.float32), 0.0, 1.0),
        roughness=float(params.specular_roughness),
    )
