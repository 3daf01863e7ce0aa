"""Wall time of one 0.5 s communication step (500 RK4 sub-steps) through ``Plant.step``,
against an almost empty step (one sub-step of 1 us) as the fmpy/Python call overhead.

    python benchmarks/plant_step.py [--repeats N] [--rounds R] [--fmu FMU] [--baseline FMU]

With ``--baseline`` a second FMU (e.g. one built from an older commit) is timed in
alternating rounds on the same machine and the ratios to it are printed: on a
loaded machine only such same-run ratios are comparable. Times are medians over
the repeats of a round, then the median over the rounds.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from nmpc.plant_fmu.plant import Plant

Q0 = [0.2, 0.5, -0.7, 0.4]


def _median_us(plant: Plant, V: np.ndarray, dt: float, n: int) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        plant.step(V, dt)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def _round(p: Plant, V: np.ndarray, repeats: int) -> tuple[float, float, float]:
    """(0.5 s Plant.step, 1 us Plant.step, 0.5 s fmi2DoStep alone) in us."""
    p.reset(Q0)
    _median_us(p, V, 0.5, 50)  # warm-up
    full = _median_us(p, V, 0.5, repeats)
    p.reset(Q0)
    empty = _median_us(p, V, 1e-6, repeats)
    # the FMU's own time per step: the same step straight through fmi2DoStep
    p.reset(Q0)
    do_step, c = p._do_step, p._c
    st = p.get_state()
    raw_times = []
    for _ in range(repeats):
        p.set_state(st)
        t0 = time.perf_counter()
        do_step(c, 0.0, 0.5, 1)
        raw_times.append(time.perf_counter() - t0)
    return full, empty, statistics.median(raw_times) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--fmu", default=None, help="FMU to time (default: the one Plant() builds)")
    ap.add_argument("--baseline", default=None, help="second FMU, timed in alternating rounds")
    args = ap.parse_args()
    V = np.random.default_rng(0).uniform(-5, 5, 4)
    plants = {"fmu": Plant(args.fmu) if args.fmu else Plant()}
    if args.baseline:
        plants["baseline"] = Plant(args.baseline)
    res: dict[str, list[tuple[float, float, float]]] = {k: [] for k in plants}
    try:
        for _ in range(args.rounds):
            for k, p in plants.items():
                res[k].append(_round(p, V, args.repeats))
    finally:
        for p in plants.values():
            p.close()
    med = {k: [statistics.median(r[i] for r in v) for i in range(3)] for k, v in res.items()}
    for k, (full, empty, raw) in med.items():
        print(f"[{k}] median over {args.rounds} rounds of {args.repeats} steps")
        print(f"  Plant.step 0.5 s (500 RK4 sub-steps): {full:8.1f} us")
        print(f"  Plant.step 1 us (1 RK4 sub-step):     {empty:8.1f} us  (fmpy/Python overhead)")
        print(f"  fmi2DoStep 0.5 s alone (ctypes):      {raw:8.1f} us")
        print(
            f"  per RK4 sub-step: {raw / 500 * 1e3:.0f} ns; overhead share of a 0.5 s step: "
            f"{empty / full:.3f}"
        )
    if args.baseline:
        (f, _, r), (bf, _, br) = med["fmu"], med["baseline"]
        print(f"ratio to baseline: Plant.step 0.5 s {f / bf:.3f}, fmi2DoStep 0.5 s {r / br:.3f}")


if __name__ == "__main__":
    main()
