# Two entry points for a new user (see README): `make run` and `make test`.
# Everything installs into .venv; a stamp file re-installs only when pyproject.toml changes.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python

.PHONY: run test setup setup-dev serve openapi bench clean

run: setup
	PY=$(PY) bash scripts/main.sh

test: setup-dev
	PY=$(PY) bash scripts/test.sh

setup: $(VENV)/.stamp-all
setup-dev: $(VENV)/.stamp-dev

$(VENV)/.stamp-%: pyproject.toml
	bash scripts/system-deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[$*]"
	touch $@

serve: setup
	$(PY) -m service

openapi: setup
	$(PY) -m service.openapi

bench: setup-dev
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
