# Two entry points, both idempotent: `make run` (set-up, then the main job) and `make test`
# (set-up, then lint and the test suite). Set-up is redone only when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MPLBACKEND := Agg

.PHONY: run test setup lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	@# torch first: the pinned CPU wheel, so nothing pulls a CUDA build
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	@# robomimic is a test-only peer reader; its torchvision pin does not import beside CPU torch
	$(PY) -m pip install --quiet --no-deps robomimic==0.3.0
	$(PY) -m pip install --quiet psutil termcolor tensorboardX imageio
	@if [ "$$(id -u)" = 0 ] && ! ldconfig -p | grep -q libOSMesa.so; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6; fi
	@touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/stablenode demo --shape Angle --out runs/demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) runs .pytest_cache
