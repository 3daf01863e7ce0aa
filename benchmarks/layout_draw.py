"""Time to draw random feasible layouts (``nmpc layout random``): the start-posture reuse
of :data:`nmpc.controller.layout.REUSE_START` against the multi-start search per candidate
sphere, on the same seeds in one process::

    python benchmarks/layout_draw.py [--seeds 1 2 3 4] [--workflow paper] [--spheres 4]

Prints per seed and mode the seconds, whether a layout was found and its sphere count, then
the ratio of the total times. Both modes give feasible layouts (the same fine check); they
may differ, since a candidate sphere can be refused by one and kept by the other.
"""

from __future__ import annotations

import argparse
import time

from nmpc import NmpcError
from nmpc.controller import layout as L
from nmpc.workflows.schema import builtin_workflow


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--workflow", default="paper")
    ap.add_argument("--spheres", type=int, default=4)
    args = ap.parse_args()
    base = builtin_workflow(args.workflow)
    rules = L.LayoutRules(n_spheres=args.spheres)
    total = {True: 0.0, False: 0.0}
    print(f"{'seed':>4s} {'mode':>12s} {'time [s]':>9s} result", flush=True)
    for seed in args.seeds:
        for reuse in (True, False):
            L.REUSE_START = reuse
            t = time.perf_counter()
            try:
                lay = L.random_layout(seed, rules, base)
                res = f"{len(lay.obstacles)} spheres, q0 {[round(v, 1) for v in lay.q0_deg]}"
            except NmpcError as err:
                res = f"none: {err}"
            dt = time.perf_counter() - t
            total[reuse] += dt
            mode = "reuse" if reuse else "multi-start"
            print(f"{seed:4d} {mode:>12s} {dt:9.1f} {res}", flush=True)
    L.REUSE_START = True
    print(
        f"total: reuse {total[True]:.1f} s, multi-start {total[False]:.1f} s, "
        f"ratio {total[False] / max(total[True], 1e-9):.2f}x"
    )


if __name__ == "__main__":
    main()
