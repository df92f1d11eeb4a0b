# Every target creates the environment it needs: `make test` and `make demo` work on a fresh clone.
PYTHON ?= python3
SHELL := /bin/bash
# A failing stage in a pipe fails the target.
.SHELLFLAGS := -o pipefail -ec
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install test test-all demo lint bench clean

install: $(STAMP)

# The Khronos glTF validator (npm) that tests/test_export.py runs on exported files.
VALIDATOR := tests/gltf/node_modules/gltf-validator/package.json
$(VALIDATOR): tests/gltf/package.json tests/gltf/package-lock.json
	cd tests/gltf && npm ci --no-audit --no-fund --loglevel=error
	touch $(VALIDATOR)

# three.js and puppeteer-core for the checks in a real browser (tests/viewers; Chromium itself
# comes from the system: .ci/run installs Debian's).
VIEWERS := tests/viewers/node_modules/three/package.json
$(VIEWERS): tests/viewers/package.json tests/viewers/package-lock.json
	cd tests/viewers && npm ci --no-audit --no-fund --loglevel=error
	touch $(VIEWERS)

# Re-installs only when pyproject.toml changes; safe to run again and again.
$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "m3d needs Python >= 3.11; set PYTHON=python3.11")'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test,dev]'
	touch $(STAMP)

# The default suite (CI runs this); slow tests are left to `make test-all`.
test: $(STAMP) $(VALIDATOR) $(VIEWERS)
	$(BIN)/python -m pytest -m "not slow"

test-all: $(STAMP) $(VALIDATOR) $(VIEWERS)
	$(BIN)/python -m pytest

# The main job on the builtin priors, as a pipe: `m3d coarse` (pixel prior) into `m3d refine`
# (latent prior) into `m3d export` (a textured .glb), with each checkpoint kept by tee; then a
# turntable of the .glb from `m3d render`, each result scored against the builtin world's ground
# truth, what the builtin priors believe, and the world they learned from.
demo: $(STAMP)
	mkdir -p demo
	$(BIN)/m3d coarse "a red cube" --seed 0 --preview demo --overwrite | tee demo/cube.field.m3d \
	  | $(BIN)/m3d refine --preview demo --overwrite | tee demo/cube.mesh.m3d \
	  | $(BIN)/m3d export -o demo/cube.glb --overwrite
	$(BIN)/m3d render demo/cube.glb -o demo/cube.gif --views 36 --size 160 --overwrite
	$(BIN)/m3d eval demo/cube.field.m3d --prompt "a red cube" > demo/cube.field.eval.json
	$(BIN)/m3d eval demo/cube.mesh.m3d --prompt "a red cube" > demo/cube.mesh.eval.json
	$(BIN)/m3d eval demo/cube.glb --prompt "a red cube" | tee demo/cube.glb.eval.json
	$(BIN)/m3d prior sample "a red cube, front view" -n 8 -o demo/pixel-prior.png --overwrite
	$(BIN)/m3d prior sample "a red cube with white stripes, front view" --prior builtin:latent \
	  -n 4 -o demo/latent-prior.png --overwrite
	$(BIN)/python -m m3d.world.gallery demo/world-renders.png
	@echo "demo: wrote demo/cube.glb (the textured mesh) and its turntable demo/cube.gif; the checkpoints demo/cube.field.m3d and demo/cube.mesh.m3d with previews demo/coarse.png and demo/refine.png; scores demo/*.eval.json; demo/*-prior.png"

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
	$(BIN)/python bench/marching_tets.py

clean:
	rm -rf $(VENV) demo .pytest_cache .ruff_cache tests/gltf/node_modules tests/viewers/node_modules
