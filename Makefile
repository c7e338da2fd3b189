# LLGD's one entry point. The project's virtual environment lives in .venv in the checkout.
# Run `make help` for the targets.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# torch is pinned to the CPU wheel on this machine's disk and installed first, so that the
# range in pyproject.toml is already satisfied and no CUDA build is pulled in.
TORCH_PIN ?= torch==2.13.0
PYTEST_ARGS ?=
SOAK_ARGS ?=
SHEET ?= docs/contact_sheet.png
MODEL_DIR ?= models/default
EVAL_JSON ?= $(MODEL_DIR)/evaluation.json
RUN_DIR ?= runs/default
REGRESSION_DIR ?= models/regression
BUNDLE_DIR ?= bundles/default
TRAIN_ARGS ?=
REFIT_ARGS ?=
# the data source for make model and make evaluate (docs/real-data.md), e.g.
# DATA_ARGS="--set data.source=folder --set data.root=photos"; the refit and the export take the run's own
DATA_ARGS ?=

.PHONY: help install test sheet bench bench-data bench-http lock clean model evaluate bundle serve
.PHONY: browser
.PHONY: docker image-test buildah
.PHONY: soak

help:
	@echo "make serve       install, build the default bundle if needed, and serve it on LLGD_HOST:LLGD_PORT (127.0.0.1:8000)"
	@echo "make install     create $(VENV) with torch (CPU) and the train, serve and dev extras"
	@echo "make test        install, then run the whole test suite (what CI runs)"
	@echo "make browser     install chromium + chromium-driver with apt-get when missing (root; the demo page's test needs them)"
	@echo "make sheet       install, then render a contact sheet of the synthetic test set to $(SHEET)"
	@echo "make bench       the benchmark suite (5 tables, ~3 min): bench/results/*.json and docs/benchmarks.md"
	@echo "make bench-data  time the synthetic generator (10,000 samples at 224 px on 2 processes)"
	@echo "make bench-http  p50/p90/p99 over HTTP for a 640x480 JPEG at 1, 3 and 10 steps, with the server's stage times"
	@echo "make soak        5 minutes of steady load on one service: p99 and RSS per window, flat or not (SOAK_ARGS=--minutes 1)"
	@echo "make model       train the default model from scratch on 2 CPU cores into $(RUN_DIR), then refit its heads into $(RUN_DIR)/refit"
	@echo "make evaluate    evaluate $(MODEL_DIR)/model.pt on the fixed test splits into EVAL_JSON=$(EVAL_JSON)"
	@echo "make bundle      export $(MODEL_DIR)/model.pt as one ONNX model bundle, float32 and int8, into BUNDLE_DIR=$(BUNDLE_DIR) (measurements: $(BUNDLE_DIR).report.json)"
	@echo "make lock        re-lock the runtime (serve) dependencies into requirements/serve.lock"
	@echo "make docker      build the service image $(IMAGE) (needs a Docker engine; none runs on the project's machines)"
	@echo "make image-test  build the Dockerfile for real with buildah (no Docker engine; root) and check the image's CMD: uid, no torch, health, /readyz, /grasp, SIGTERM"
	@echo "make clean       remove $(VENV), build/ and the walkthrough's outputs (scene.png, annotated.png, client-env/, eval.json, predictions.png)"

$(VENV)/.installed: pyproject.toml client/pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH_PIN)
	$(PIP) install -q -e '.[train,serve,dev]'
	$(PIP) install -q -e './client[draw]'
	touch $@

install: $(VENV)/.installed

test: install browser
	$(PY) -m pytest -n 2 $(PYTEST_ARGS)

# The demo page's test (tests/client/test_demo_page.py) drives Debian's chromium with its
# chromedriver: installed here when missing and we are root (as CI is), without a prompt.
browser:
	@if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver || \
	    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver; }; \
	  else echo "make browser: install chromium and chromium-driver (apt-get, as root) for the demo page's test"; fi; \
	fi

sheet: install
	$(PY) -m model.data.contact_sheet --split test_unseen --count 24 --out $(SHEET)

bench-data: install
	$(PY) bench/synthetic_speed.py --count 10000 --image-size 224 --workers 2

# stage 1 trains everything jointly into RUN_DIR; stage 2 (model.refit) trains the heads on
# the frozen encoder's conditions into RUN_DIR/refit, whose model.pt is the result
model: install
	$(PY) -m model.train --set run_dir=$(RUN_DIR) $(DATA_ARGS) $(TRAIN_ARGS)
	$(PY) -m model.refit --set checkpoint=$(RUN_DIR)/model.pt --set run_dir=$(RUN_DIR)/refit $(REFIT_ARGS)

evaluate: install
	$(PY) -m model.evaluate --checkpoint $(MODEL_DIR)/model.pt --json $(EVAL_JSON) --full $(DATA_ARGS) \
		$(if $(wildcard $(REGRESSION_DIR)/model.pt),--regression $(REGRESSION_DIR)/model.pt)

bench-http: install $(BUNDLE_DIR)/manifest.json
	$(PY) -m bench.http_latency --bundle $(BUNDLE_DIR) --requests 100

bench: install
	$(PY) -m bench --bundle $(BUNDLE_DIR)

soak: install $(BUNDLE_DIR)/manifest.json
	$(PY) -m bench.soak --bundle $(BUNDLE_DIR) $(SOAK_ARGS)

# One folder with both precisions of the encoders (int8: the text encoder's MatMuls and the
# image encoder's convolutions), the same bytes on every run; the service picks one where it
# runs (LLGD_PRECISION, docs/export.md). What the export measures goes to $(BUNDLE_DIR).report.json.
bundle: install $(EVAL_JSON)
	$(PY) -m export --checkpoint $(MODEL_DIR)/model.pt --evaluation $(EVAL_JSON) --out $(BUNDLE_DIR) --quantize int8

# The bundle records EVAL_JSON's numbers in its manifest: a model with none is evaluated
# first (a model never evaluated would otherwise end the export in a FileNotFoundError).
$(EVAL_JSON):
	@echo "make bundle: $(EVAL_JSON) is missing: run 'make evaluate MODEL_DIR=$(MODEL_DIR)' first (it writes it)" >&2; exit 1

# core/manifest.py holds the bundle format version: a newer format rebuilds the bundle
$(BUNDLE_DIR)/manifest.json: $(MODEL_DIR)/model.pt core/manifest.py
	$(MAKE) bundle

serve: install $(BUNDLE_DIR)/manifest.json
	LLGD_BUNDLE_DIR=$(BUNDLE_DIR) $(PY) -m service

# Not runnable here (no Docker engine on the project's machines): tests/deploy checks the
# Dockerfile statically and runs its runtime stage in a fresh venv instead. docs/deploy.md.
IMAGE ?= llgd:0.1.0
docker:
	@docker info >/dev/null 2>&1 || { echo "make docker: no Docker engine reachable here; where one runs: docker build -t $(IMAGE) ."; exit 1; }
	docker build -t $(IMAGE) .

# The Dockerfile built for real without a Docker engine: buildah builds it from a stand-in
# python:3.11-slim (debootstrap'ed Debian bookworm, built once and kept in buildah's store)
# with this machine's pip sources as build arguments and read-only mounts, then runs the
# image's CMD and checks it (deploy/image_test.py). Root, as CI; not part of `make test`
# (the build takes most of 10 minutes; tests/deploy/ checks the Dockerfile in seconds).
image-test: install buildah $(BUNDLE_DIR)/manifest.json
	$(PY) -m deploy.image_test --bundle $(BUNDLE_DIR)

# buildah and debootstrap from Debian, installed when missing and we are root (as `browser`).
buildah:
	@if ! command -v buildah >/dev/null || ! command -v debootstrap >/dev/null; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -q buildah debootstrap || \
	    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q buildah debootstrap; }; \
	  else echo "make image-test: buildah and debootstrap are missing: apt-get install buildah debootstrap (as root)" >&2; exit 1; fi; \
	fi

lock: install
	$(PIP) install -q pip-tools
	$(VENV)/bin/pip-compile --quiet --extra serve --strip-extras --no-emit-index-url --no-emit-find-links \
		--annotation-style line -o requirements/serve.lock pyproject.toml

# The README's walkthrough writes these into the checkout (git ignores them).
WALKTHROUGH := scene.png annotated.png client-env eval.json predictions.png
clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis $(WALKTHROUGH)
