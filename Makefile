# Two entry points, both idempotent: `make run` (set-up, then the main job) and `make test`
# (set-up, then lint and the test suite). Set-up is redone only when pyproject.toml,
# constraints.txt or this file changes; constraints.txt pins the tested versions.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MPLBACKEND := Agg

.PHONY: run demo test test-fast docs setup lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	@# torch first: the pinned CPU wheel, so nothing pulls a CUDA build
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	@# robomimic is a test-only peer reader; its torchvision pin does not import beside CPU torch
	$(PY) -m pip install --quiet --no-deps robomimic==0.3.0
	$(PY) -m pip install --quiet -c constraints.txt psutil termcolor tensorboardX
	@if [ "$$(id -u)" = 0 ] && ! ldconfig -p | grep -q libOSMesa.so; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6; fi
	@touch $(STAMP)

# The main job: 120 scripted demos -> train the image-only policy (the default recipe,
# `stablenode train --show-recipe`) -> 1000-trial evaluation (the trained policy beside the
# blind and expert baselines on the same trials). Everything it writes stays under runs/. Each
# stage reuses what is already done: the dataset if it exists, the checkpoint through
# --resume, the trials already in the JSONL. The demos carry the wrist camera too, so robomimic's
# image agents (`stablenode baseline bc-rnn`) train on the same file.
DATA := runs/datasets/lift_scripted.hdf5
RUN := runs/lift120_image

run: $(STAMP)
	@test -f $(DATA) || $(VENV)/bin/stablenode collect --demos 120 --seed 0 --workers 2 \
		--wrist-camera --out $(DATA)
	$(VENV)/bin/stablenode train --dataset $(DATA) --out $(RUN) --resume
	$(VENV)/bin/stablenode evaluate --checkpoint $(RUN)/model.pt --trials 1000 --workers 2 \
		--seed 0 --out $(RUN)/evaluation

demo: $(STAMP)
	$(VENV)/bin/stablenode demo --shape Angle --out runs/demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# The docs site (mkdocs.yml): guides and results from docs/, API pages from the docstrings;
# strict, so a broken page or docstring fails `make test`. Built into runs/site.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

# Two xdist workers (one per core); tests that start Ray share one worker (tests/conftest.py).
test: lint docs
	$(PY) -m pytest -q -n 2 --dist loadgroup --durations=10

# The developer's loop: math, CLI and I/O, no simulator and nothing marked slow.
test-fast: lint
	$(PY) -m pytest -q -n 2 -m "not sim and not slow" --durations=10

clean:
	rm -rf $(VENV) runs .pytest_cache
