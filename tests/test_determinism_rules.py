"""Infinigen-style guard: library code draws randomness only from explicit seeds and never
writes the wall clock; inputs are never unpickled."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ["hdri", "renderers", "datagen", "nersemble_scan", "manifests"]

BANNED = {
    r"\bnp\.random\.(seed|rand|randn|randint|random|choice|uniform|normal|shuffle|permutation)\(": "global NumPy RNG",
    r"^\s*import random\b|^\s*from random import": "the stdlib global RNG",
    r"\btorch\.manual_seed\(": "torch's global RNG (use a torch.Generator)",
    r"\btime\.time\(\)|\bdatetime\.(datetime\.)?now\(|\bdatetime\.utcnow\(": "the wall clock (use perf_counter for timings)",
    r"allow_pickle\s*=\s*True": "unpickling input data",
    r"\bpickle\.loads?\(": "unpickling input data",
}
# lease clock: manifests.writers compares the file system's clock with mtimes (lease ages); it is never written
ALLOWED_CLOCK = re.compile(r"timestamp|lease clock", re.IGNORECASE)


def test_no_global_rng_no_clock_no_pickle():
    offences = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            for lineno, line in enumerate(path.read_text().splitlines(), 1):
                for pattern, why in BANNED.items():
                    if re.search(pattern, line) and not (why.startswith("the wall") and ALLOWED_CLOCK.search(line)):
                        offences.append(f"{path.relative_to(REPO)}:{lineno}: {why}: {line.strip()}")
    assert not offences, "\n".join(offences)
