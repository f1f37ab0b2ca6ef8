# Dwell. `make reproduce` runs the whole paper; `make test` runs the tests.
# Both bootstrap .venv on first use (torch 2.13.0 CPU first, so no CUDA build is pulled;
# TORCH_INDEX=<url> takes torch from that wheel index, as CI does).
PYTHON ?= python3
TORCH_INDEX ?=
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: reproduce test lint bench clean-store

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

reproduce: $(STAMP)   ## the full paper reproduction (experiment=paper, target=report)
	$(PY) -m pipeline $(ARGS)

test: $(STAMP)        ## unit + integration tests (smoke preset, temp dirs), one process per CPU
	$(PY) -m pytest -q -n auto --dist loadgroup --durations=25 $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check pipeline models tests bench

bench: $(STAMP)       ## benchmark scripts; each prints its figures (bench_cli: start-up and cached runs)
	@for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean-store:          ## drop the stage store (all cached artifacts)
	rm -rf data/*/
