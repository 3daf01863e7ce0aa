"""Wall time of one 0.5 s communication step (500 RK4 sub-steps) through ``Plant.step``,
against an almost empty step (one sub-step of 1 us) as the fmpy/Python call overhead.

    python benchmarks/plant_step.py [--repeats N]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from nmpc.plant_fmu.plant import Plant


def _median_us(plant: Plant, V: np.ndarray, dt: float, n: int) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        plant.step(V, dt)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=2000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with Plant() as p:
        p.reset([0.2, 0.5, -0.7, 0.4])
        V = rng.uniform(-5, 5, 4)
        _median_us(p, V, 0.5, 50)  # warm-up
        full = _median_us(p, V, 0.5, args.repeats)
        p.reset([0.2, 0.5, -0.7, 0.4])
        empty = _median_us(p, V, 1e-6, args.repeats)
        # the FMU's own time per step: the same step straight through fmi2DoStep
        p.reset([0.2, 0.5, -0.7, 0.4])
        do_step, c = p._do_step, p._c
        st = p.get_state()
        raw_times = []
        for _ in range(args.repeats):
            p.set_state(st)
            t0 = time.perf_counter()
            do_step(c, 0.0, 0.5, 1)
            raw_times.append(time.perf_counter() - t0)
        raw = statistics.median(raw_times) * 1e6
    print(f"Plant.step 0.5 s (500 RK4 sub-steps): {full:8.1f} us median over {args.repeats}")
    print(f"Plant.step 1 us (1 RK4 sub-step):     {empty:8.1f} us  (fmpy/Python overhead)")
    print(f"fmi2DoStep 0.5 s alone (ctypes):      {raw:8.1f} us median")
    print(f"per RK4 sub-step: {(raw) / 500 * 1e3:.0f} ns; overhead share of a 0.5 s step: {empty / full:.3f}")
    print(f"ratio 0.5 s step / empty step: {full / empty:.1f}")


if __name__ == "__main__":
    main()
