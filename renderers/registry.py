"""Renderer name → backend module. The only place that knows which backends exist.

Backends are imported on first use (bpy and mitsuba are heavy); each backend module imports only
:mod:`renderers.passes` (the contract) and lower modules, never :mod:`renderers.outputs`, so there is no cycle.
"""

from __future__ import annotations

import importlib
from types import ModuleType

BACKENDS: dict[str, str] = {
    "blender": "renderers.blender_backend",
    "mitsuba": "renderers.mitsuba_backend",
}
RENDERERS = tuple(BACKENDS)


def get_backend(name: str) -> ModuleType:
    """The backend module registered as ``name`` (``render(scene, scan, env, shadow_light_dir=None)``)."""
    if name not in BACKENDS:
        raise ValueError(f"unknown renderer {name!r}; choose one of {RENDERERS}")
    return importlib.import_module(BACKENDS[name])
