# Every target creates the environment it needs: `make test` and `make demo` work on a fresh clone.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install test test-all demo lint bench clean

install: $(STAMP)

# Re-installs only when pyproject.toml changes; safe to run again and again.
$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "m3d needs Python >= 3.11; set PYTHON=python3.11")'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test,dev]'
	touch $(STAMP)

# The default suite (CI runs this); slow tests are left to `make test-all`.
test: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

test-all: $(STAMP)
	$(BIN)/python -m pytest

# The most complete real job m3d can do until the stages land: render builtin-world scenes with
# the rasterizer (what the builtin priors train on), sample the cameras of both stages and the
# preview orbit as a stage would see them, and show their view labels.
demo: $(STAMP)
	mkdir -p demo
	$(BIN)/python -m m3d.world.gallery demo/world-renders.png
	$(BIN)/m3d cameras --stage coarse -n 16 --seed 0 -o demo/coarse-cameras.jsonl --overwrite
	$(BIN)/m3d cameras --stage refine -n 16 --seed 0 -o demo/refine-cameras.jsonl --overwrite
	$(BIN)/m3d cameras --orbit -n 8 -o demo/orbit-cameras.jsonl --overwrite
	$(BIN)/python -c 'import json, collections; \
	  [print(f, dict(collections.Counter(json.loads(l)["view"] for l in open(f)))) \
	   for f in ("demo/coarse-cameras.jsonl", "demo/refine-cameras.jsonl", "demo/orbit-cameras.jsonl")]'
	@echo "demo: wrote demo/world-renders.png and demo/*-cameras.jsonl"

lint: $(STAMP)
	$(BIN)/ruff check m3d tests bench
	$(BIN)/ruff format --check m3d tests bench

# Benchmarks print JSON lines; numbers are recorded in docs/performance.md. Their extra
# dependencies (the Embree baseline) are installed here, not for the tests.
bench: $(STAMP)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[bench]'
	$(BIN)/python bench/cli_startup.py
	$(BIN)/python bench/checkpoint_io.py
	$(BIN)/python bench/raster.py
	$(BIN)/python bench/world.py
	$(BIN)/python bench/priors.py

clean:
	rm -rf $(VENV) demo .pytest_cache .ruff_cache
