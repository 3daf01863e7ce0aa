"""FMU build time: cold (compile + zip into a fresh cache) and cached (hash check only).

python benchmarks/fmu_build.py
"""

from __future__ import annotations

import os
import tempfile
import time

from nmpc.plant_fmu import build


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["NMPC_CACHE_DIR"] = tmp
        t0 = time.perf_counter()
        build.ensure_fmu()
        cold = time.perf_counter() - t0
        n = 20
        t0 = time.perf_counter()
        for _ in range(n):
            build.ensure_fmu()
        cached = (time.perf_counter() - t0) / n
    print(f"cold build:   {cold * 1e3:8.1f} ms")
    print(f"cached build: {cached * 1e3:8.3f} ms  (ratio cold/cached {cold / cached:.0f})")


if __name__ == "__main__":
    main()
