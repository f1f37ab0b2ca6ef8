# CI for your fork of Dwell: tests, plus a smoke reproduction whose stage store is cached
# between runs. The store is content-addressed (stage name + resolved stage config +
# input keys + a hash of the stage's code), so restoring an older store and rerunning
# recomputes exactly the stages a push changed and the stages that consume them.
name: ci
on:
  push:
  pull_request:

jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
          cache: pip
      - name: Key of the stage store
        id: store
        # tracked files only: __pycache__ and the run's own outputs never change the key
        run: echo "hash=$(git ls-files -s pipeline models conf | sha256sum | cut -c1-16)" >> "$GITHUB_OUTPUT"
      - name: Restore the stage store
        id: restore
        uses: actions/cache/restore@v4
        with:
          path: data
          # exact hit when neither conf/ nor any code changed ...
          key: dwell-store-${{ steps.store.outputs.hash }}
          # ... otherwise the newest store: unchanged stages are hits, changed ones recompute
          restore-keys: dwell-store-
      - name: Install (torch from the CPU wheel index, never the CUDA build)
        run: make .venv/.installed TORCH_INDEX=https://download.pytorch.org/whl/cpu
      - name: Tests
        run: make test
      - name: Smoke reproduction (cached stages are skipped)
        if: success() || failure()
        run: make reproduce ARGS="experiment=smoke tracking=none"
      - name: Save the stage store
        if: always() && steps.restore.outputs.cache-hit != 'true'
        uses: actions/cache/save@v4
        with:
          path: data
          key: ${{ steps.restore.outputs.cache-primary-key }}
      - name: Upload the smoke report (also when the tests fail)
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: smoke-report
          path: outputs/reports/smoke
          if-no-files-found: warn
