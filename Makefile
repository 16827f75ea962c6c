# drape — two commands:  make test  |  make serve
PY ?= python3.11
VENV ?= .venv
SERVE_VENV ?= .venv-serve
export ANNY_CACHE_DIR ?= $(CURDIR)/.cache/anny
export WARP_CACHE_PATH ?= $(CURDIR)/.cache/warp

.PHONY: test env serve-env serve clean

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -c constraints.txt -e '.[train,dev]'
	touch $@

env: $(VENV)/.installed

## Create the full environment if missing and run the whole test suite.
## Two pytest processes: the serving side (ONNX Runtime, OpenVINO, uvicorn, nginx, Chromium) and the
## training side (torch, Anny, Warp, Newton).  In one long process with all of them loaded the suite
## died of a segmentation fault near its end, at a different test each time.
SERVING_TESTS = $(wildcard tests/test_service_*.py) tests/test_deploy.py tests/test_docker.py tests/test_viewer.py \
	tests/test_bundle.py tests/test_bundle_manifest.py tests/test_merge.py tests/test_conftest_skips.py \
	tests/test_eval_bundle.py tests/test_coverage.py tests/test_render.py tests/test_rewrite.py tests/test_bench.py \
	tests/test_triton.py tests/test_sampling_plan.py tests/test_vertex_decode.py
test: $(VENV)/.installed
	scripts/install-system-deps.sh
	$(VENV)/bin/python -m pytest -q $(SERVING_TESTS)
	$(VENV)/bin/python -m pytest -q tests $(addprefix --ignore=,$(SERVING_TESTS))

$(SERVE_VENV)/.installed: pyproject.toml constraints.txt
	test -x $(SERVE_VENV)/bin/python || $(PY) -m venv $(SERVE_VENV)
	$(SERVE_VENV)/bin/pip install -q --upgrade pip
	$(SERVE_VENV)/bin/pip install -q -c constraints.txt -e .
	touch $@

serve-env: $(SERVE_VENV)/.installed

## Serving-only environment (no torch) and the HTTP service on 127.0.0.1:8000 with the default bundle.
## Settings: DRAPE_* variables (docs/SERVICE.md), e.g. make serve DRAPE_BACKEND=cpu DRAPE_API_KEY=...
SERVE_BUNDLE ?= models/bundles/default
SERVE_HOST ?= 127.0.0.1
SERVE_PORT ?= 8000
serve: $(SERVE_VENV)/.installed
	$(SERVE_VENV)/bin/drape serve --bundle $(SERVE_BUNDLE) --host $(SERVE_HOST) --port $(SERVE_PORT)

## The deployment for real: a private Docker daemon (loopback only), the image built and run, the
## compose test override behind nginx (docs/DEPLOY.md).  Installs docker.io and mmdebstrap when missing.
.PHONY: docker-test
docker-test: $(VENV)/.installed
	scripts/install-system-deps.sh docker.io mmdebstrap
	scripts/docker-test.sh

## Reliability at full length (issue 14): 8 clients x 60 s on the default bundle, overload, the stream
## under a fast sender, memory over 1000 requests, broken bundles, SIGTERM under load, and the contract
## and decoder fuzzing with more examples; figures to docs/results/reliability.json (docs/RELIABILITY.md).
.PHONY: soak
soak: $(VENV)/.installed
	$(VENV)/bin/python scripts/soak.py

clean:
	rm -rf $(VENV) $(SERVE_VENV) .cache
