# Example CI for users: install nmpc-arm, run the tests and the smoke pipeline,
# keep the report and the run logs as artefacts. The pipeline exits non-zero when
# a [checks] gate of the workflow fails, so the job gates on control quality.
name: nmpc pipeline
on: [push, pull_request]
jobs:
  smoke:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install (CPU torch first, then the project)
        run: |
          pip install torch --index-url https://download.pytorch.org/whl/cpu
          pip install -e ".[dev]"
      - name: Tests
        run: python -m pytest -q
      - name: Smoke pipeline
        run: nmpc pipeline workflows/smoke.toml --out pipeline-out --quiet
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: nmpc-report
          path: |
            pipeline-out/report
            pipeline-out/runs
            pipeline-out/manifest.json
