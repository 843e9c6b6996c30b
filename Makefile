# Each target bootstraps its own virtual environment in .venv.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: serve test test-fast lint bench db default-db clean web

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	# compile the engine's numba kernels once (cached beside the source)
	$(BIN)/python -c 'import posecast.engine.idle.kernels.compiled'
	touch $(STAMP)

# The browser viewer (clients/web): npm ci, then build.mjs copies the page and three.js
# into server/posecast/static (generated, git-ignored), which the daemon serves at /.
WEB := clients/web
WEB_STAMP := server/posecast/static/BUILD.json

$(WEB)/node_modules/.package-lock.json: $(WEB)/package-lock.json
	cd $(WEB) && npm ci --no-audit --no-fund

$(WEB_STAMP): $(WEB)/node_modules/.package-lock.json $(WEB)/build.mjs $(wildcard $(WEB)/src/*)
	node $(WEB)/build.mjs

web: $(WEB_STAMP)

serve: $(STAMP) $(WEB_STAMP)
	$(BIN)/posecast serve --demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: lint $(WEB_STAMP)
	$(BIN)/python -m pytest

# The quick lane: no real motion-capture build, no server subprocess, no browser (~1 min).
test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m 'not mocap and not server and not browser and not slow'

bench: $(STAMP)
	$(BIN)/posecast bench all

db: $(STAMP)
	$(BIN)/posecast db build ../shared/mocap -o build/mocap.db

# The built-in database (server/posecast/data/default.db.gz, committed), from ReActIdle and
# ACCAD only, with their licences beside it: reproducible byte for byte.
default-db: $(STAMP)
	$(BIN)/posecast db build-default --mocap ../shared/mocap

clean:
	rm -rf $(VENV) build .mypy_cache .ruff_cache .pytest_cache server/posecast/static $(WEB)/node_modules
