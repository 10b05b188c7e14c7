"""The one place where the Mitsuba 3 variant is chosen.

``llvm_ad_rgb`` needs libLLVM >= 15 (Debian 12: apt package ``libllvm19``); when it cannot
be initialised we fall back to ``scalar_rgb`` with a warning. Set ``OPENDELIGHT_MITSUBA_VARIANT``
to force a variant.
"""

from __future__ import annotations

import logging
import os
from types import ModuleType

log = logging.getLogger(__name__)

PREFERRED_VARIANTS = ("llvm_ad_rgb", "scalar_rgb")
_chosen: str | None = None


def mitsuba() -> ModuleType:
    """Import mitsuba with the toolkit's variant set; returns the module."""
    global _chosen
    import mitsuba as mi

    if _chosen is not None:
        return mi
    forced = os.environ.get("OPENDELIGHT_MITSUBA_VARIANT")
    candidates = (forced,) if forced else PREFERRED_VARIANTS
    errors = []
    for variant in candidates:
        try:
            mi.set_variant(variant)
            # Force JIT initialisation now so a missing libLLVM surfaces here, not mid-render.
            mi.load_dict({"type": "scene"})
        except Exception as exc:  # noqa: BLE001 - any init failure means "try the next variant"
            errors.append(f"{variant}: {exc}")
            continue
        if variant != PREFERRED_VARIANTS[0] and not forced:
            log.warning(
                "Mitsuba variant %s unavailable (%s); falling back to %s (slower). Install libLLVM >= 15 "
                "(Debian 12: apt-get install libllvm19).",
                PREFERRED_VARIANTS[0],
                errors[0],
                variant,
            )
        _chosen = variant
        return mi
    raise RuntimeError("no usable Mitsuba variant: " + "; ".join(errors))


def variant() -> str:
    """The variant in use (initialising Mitsuba if needed)."""
    mitsuba()
    assert _chosen is not None
    return _chosen
