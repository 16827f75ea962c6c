# drape — two commands:  make test  |  make serve
PY ?= python3.11
VENV ?= .venv
SERVE_VENV ?= .venv-serve
export ANNY_CACHE_DIR ?= $(CURDIR)/.cache/anny
export WARP_CACHE_PATH ?= $(CURDIR)/.cache/warp

.PHONY: test env serve-env clean

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -c constraints.txt -e '.[train,dev]'
	touch $@

env: $(VENV)/.installed

## Create the full environment if missing and run the whole test suite.
test: $(VENV)/.installed
	$(VENV)/bin/python -m pytest -q tests

clean:
	rm -rf $(VENV) $(SERVE_VENV) .cache
