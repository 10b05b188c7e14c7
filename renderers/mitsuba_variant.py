"""The one place where the Mitsuba 3 variant is chosen.

``llvm_ad_rgb`` needs libLLVM: Dr.Jit 1.5 aborts the process (no exception) while compiling a
``path`` render against Debian 12's LLVM 15, so we point Dr.Jit at the newest libLLVM >= 16 on the
system (``DRJIT_LIBLLVM_PATH``; Debian 12: apt package ``libllvm19``, which ``make`` installs) and
use ``scalar_rgb`` with a warning when there is none. Set ``OPENDELIGHT_MITSUBA_VARIANT`` to force a
variant, or ``DRJIT_LIBLLVM_PATH`` to choose the library.
"""

from __future__ import annotations

import logging
import os
from types import ModuleType

log = logging.getLogger(__name__)

PREFERRED_VARIANTS = ("llvm_ad_rgb", "scalar_rgb")
MIN_LLVM_MAJOR = 16
_chosen: str | None = None


def newest_libllvm() -> tuple[int, str] | None:
    """(major version, path) of the newest libLLVM shared library known to the dynamic linker."""
    import re
    import subprocess

    try:
        listing = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, check=False).stdout
    except OSError:
        return None
    best: tuple[int, str] | None = None
    for line in listing.splitlines():
        m = re.search(r"(libLLVM(?:-(\d+)\.so(?:\.\d+)*|\.so\.(\d+)(?:\.\d+)*))\s.*=>\s*(\S+)", line)
        if m:
            major = int(m.group(2) or m.group(3))
            if best is None or major > best[0]:
                best = (major, m.group(4))
    return best


def mitsuba() -> ModuleType:
    """Import mitsuba with the toolkit's variant set; returns the module."""
    global _chosen
    if _chosen is not None:
        import mitsuba as mi

        return mi
    forced = os.environ.get("OPENDELIGHT_MITSUBA_VARIANT")
    candidates = (forced,) if forced else PREFERRED_VARIANTS
    errors = []
    if not forced and not os.environ.get("DRJIT_LIBLLVM_PATH"):
        found = newest_libllvm()
        if found is not None and found[0] >= MIN_LLVM_MAJOR:
            os.environ["DRJIT_LIBLLVM_PATH"] = found[1]
        else:
            errors.append(f"llvm_ad_rgb: no libLLVM >= {MIN_LLVM_MAJOR} (found {found})")
            candidates = PREFERRED_VARIANTS[1:]
    import mitsuba as mi  # after DRJIT_LIBLLVM_PATH is set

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
                "Mitsuba variant %s unavailable (%s); falling back to %s (slower). Install libLLVM >= 16 "
                "(Debian 12: apt-get install libllvm19).",
                PREFERRED_VARIANTS[0],
                errors[0] if errors else "unknown",
                variant,
            )
        _chosen = variant
        threads = os.environ.get("OPENDELIGHT_THREADS")
        if threads:  # a pool worker gets its share of the cores (datagen.pairs.engine)
            import drjit as dr

            dr.set_thread_count(int(threads))
        return mi
    raise RuntimeError("no usable Mitsuba variant: " + "; ".join(errors))


def variant() -> str:
    """The variant in use (initialising Mitsuba if needed)."""
    mitsuba()
    assert _chosen is not None
    return _chosen
