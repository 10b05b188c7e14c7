"""Nearest-light cells (``datagen.olat.weights``): this tree against the module at another git revision, in one process.

Both modules run side by side (the other one is ``git show REV:datagen/olat/weights.py`` imported from a temp file;
it imports this tree's ``hdri``): the CPU time of building the tables a rig needs (the cube-map table, the block
table, the equirect table of the pure-yaw path), and of the cells of ``--rotations`` random rotations (yaw and tilt,
the pairs' per-item rotations: the general path) and of as many pure yaws, with the tables cached and the cells cache
cleared, interleaved in rounds (the order alternating; best of each), then the ratio this tree / REV, the CPU of
this tree's ordering of the tables' contenders by light index alone (exact ties to the lowest index) and whether
every cell is the same. Asserts nothing. On a loaded machine an A/A run (``--against HEAD``) shows the noise.

    python bench/bench_olat_weights.py --against e156f44             # the fixture's rig if present, else 331 lights
    python bench/bench_olat_weights.py --against e156f44 --height 512 --rotations 24 --rounds 5
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import math
import subprocess
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT.parent / "shared" / "fixtures" / "faceolat" / "light_pattern_metadata.json"


def _module_at(rev: str, folder: Path) -> ModuleType:
    text = subprocess.run(["git", "show", f"{rev}:datagen/olat/weights.py"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout  # fmt: skip
    path = folder / "weights_at_rev.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("weights_at_rev", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cpu(fn) -> float:
    t = time.process_time()
    fn()
    return time.process_time() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="git revision whose datagen/olat/weights.py is the baseline")
    ap.add_argument("--height", type=int, default=512, help="map height (width 2x)")
    ap.add_argument("--rotations", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--builds", type=int, default=2, help="table builds per tree")
    args = ap.parse_args()

    from datagen.olat import weights as new
    from datagen.olat.rig import LightRig, fibonacci_dome
    from hdri.sphere import rotation_y, yaw_tilt_rotation

    positions = np.asarray(json.loads(RIG.read_text())["light_positions"]) if RIG.is_file() else fibonacci_dome()
    dirs = LightRig.from_positions(positions).directions_world
    h, w = args.height, 2 * args.height
    rng = np.random.default_rng(np.random.SeedSequence([21, 9]))
    general = [yaw_tilt_rotation(*rng.uniform(-1, 1, 3) * [math.pi, 0.4, 0.4]) for _ in range(args.rotations)]
    yaws = [rotation_y(a) for a in rng.uniform(-math.pi, math.pi, args.rotations)]

    with tempfile.TemporaryDirectory() as tmp:
        old = _module_at(args.against, Path(tmp))
        trees = {f"{args.against} (before)": old, "this tree": new}
        ld = new._unit(dirs)

        def build(mod: ModuleType) -> None:
            mod._LUTS.clear()
            mod._cube_lut_for(ld)
            mod._block_lut_for(ld, mod._blocks(h, w)[1])
            mod._lut_for(ld)

        def cells(mod: ModuleType, rots: list[np.ndarray]) -> list[np.ndarray]:
            mod._CELLS.clear()
            return [mod.cell_index(h, w, dirs, r) for r in rots]

        names = list(trees)
        builds = {name: [] for name in names}
        for k in range(args.builds):
            for name in names if k % 2 == 0 else names[::-1]:
                builds[name].append(_cpu(functools.partial(build, trees[name])))
        order_ms = []  # this tree's ordering of each table's contenders by light index, alone (if it has one)
        for lut in new._LUTS.values() if hasattr(new, "_contenders_in_index_order") else ():
            cand, count = lut.candidates.reshape(-1, new.LUT_CANDIDATES), lut.contenders.ravel()
            order_ms.append(1e3 * min(_cpu(functools.partial(new._contenders_in_index_order, cand.copy(), count))
                                      for _ in range(3)))  # fmt: skip
        same = all(np.array_equal(a, b) for a, b in zip(cells(old, general + yaws), cells(new, general + yaws),
                                                          strict=True))  # fmt: skip
        per = {(name, kind): [] for name in names for kind in ("general", "yaw")}
        for k in range(args.rounds):
            for name in names if k % 2 == 0 else names[::-1]:
                for kind, rots in (("general", general), ("yaw", yaws)):
                    per[name, kind].append(_cpu(functools.partial(cells, trees[name], rots)) / len(rots))

    print(f"{len(dirs)} lights, {h}x{w} map, {args.rotations} rotations of each kind, best of {args.rounds} rounds")
    for name in names:
        print(
            f"  {name:>22}: tables {min(builds[name]):6.2f} CPU-s; cells per rotation: general "
            f"{1e3 * min(per[name, 'general']):6.1f} ms, yaw {1e3 * min(per[name, 'yaw']):6.1f} ms CPU"
        )
    a, b = names
    print(
        f"  ratio this tree / before: tables {min(builds[b]) / min(builds[a]):.3f}, general "
        f"{min(per[b, 'general']) / min(per[a, 'general']):.3f}, yaw {min(per[b, 'yaw']) / min(per[a, 'yaw']):.3f}"
    )
    if order_ms:
        print(f"  this tree's ordering of the contenders by light index: {sum(order_ms):.1f} ms CPU for its "
              f"{len(order_ms)} tables ({100 * sum(order_ms) / 1e3 / min(builds[b]):.2f} % of their build)")  # fmt: skip
    print(f"  every cell the same: {same}")


if __name__ == "__main__":
    main()
