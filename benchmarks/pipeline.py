"""Wall time of ``nmpc pipeline`` cold (empty output directory) and warm (cache hit).

    python benchmarks/pipeline.py [--workflow paper] [--out DIR]

The warm run must do no stage work; the script checks that from the manifest.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--workflow", default="paper")
    ap.add_argument("--out", type=Path, help="output directory (default: a temporary one)")
    args = ap.parse_args()

    from nmpc.workflows import load_workflow
    from nmpc.workflows.pipeline import run_pipeline

    wf = load_workflow(args.workflow)
    out = args.out or Path(tempfile.mkdtemp(prefix="nmpc-pipeline-"))
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    cold = run_pipeline(wf, out, quiet=True)
    t_cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    warm = run_pipeline(wf, out, quiet=True)
    t_warm = time.perf_counter() - t0
    manifest = json.loads((out / "manifest.json").read_text())
    print(f"workflow {wf.name}: {len(cold.ran)} stages")
    for name, art in sorted(manifest["artefacts"].items(), key=lambda kv: kv[1]["created"]):
        print(f"  {name:28s} {art['wall_s']:8.2f} s")
    print(f"cold: {t_cold:8.2f} s")
    print(
        f"warm: {t_warm:8.2f} s   (stages run: {len(warm.ran)}; cold/warm = {t_cold / t_warm:.0f}x)"
    )
    failed = [c.describe() for c in cold.checks if not c.passed]
    print("checks:", "all passed" if not failed else "; ".join(failed))
    if warm.ran:
        raise SystemExit(f"warm run re-ran {warm.ran}")
    if args.out is None:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
