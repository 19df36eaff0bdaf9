# Every target sets itself up on a fresh clone: the venv is created and the package
# installed (with the dev extra) whenever .venv is missing or pyproject.toml changed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: install lint test docs run demo benchmarks clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest
	$(MAKE) docs

docs: install
	$(VENV)/bin/sphinx-build -W --keep-going -q -b html docs docs/_build/html

# the main job: the three-step curriculum on Reacher with its defaults (resumes if interrupted)
run: install
	WANDB_MODE=$${WANDB_MODE:-offline} $(PY) recipes/curriculum/curriculum.py

demo: install
	$(PY) recipes/demo_tasks.py

benchmarks: install
	$(PY) benchmarks/envs.py

clean:
	rm -rf docs/_build outputs
