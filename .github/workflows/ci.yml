# CI for your fork of Dwell: tests, plus a smoke reproduction whose stage store is cached
# between runs. The store is content-addressed (stage name + resolved stage config +
# input keys + stage code version), so restoring the newest store and rerunning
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
      - name: Restore the stage store
        uses: actions/cache/restore@v4
        with:
          path: data
          # exact hit when neither conf/ nor any stage code changed ...
          key: dwell-store-${{ hashFiles('conf/**', 'pipeline/**', 'models/**') }}
          # ... otherwise the newest store: unchanged stages are hits, changed ones recompute
          restore-keys: dwell-store-
      - name: Tests
        run: make test
      - name: Smoke reproduction (cached stages are skipped)
        run: make reproduce ARGS="experiment=smoke tracking=none"
      - name: Save the stage store
        if: always()
        uses: actions/cache/save@v4
        with:
          path: data
          key: dwell-store-${{ hashFiles('conf/**', 'pipeline/**', 'models/**') }}
      - uses: actions/upload-artifact@v4
        with:
          name: smoke-report
          path: outputs/reports/smoke
