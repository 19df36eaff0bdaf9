# Every target sets itself up on a fresh clone: the venv is created and the package
# installed with the dev extra (the components, the simulators of the `tasks` extra, the
# `recipes` extra and the test/docs tools) whenever .venv is missing or pyproject.toml changed.
PYTHON ?= python3
# the task `make run` trains on: reacher, racecar or ant
TASK ?= reacher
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

# the main job: the three-step curriculum with its defaults, on Reacher unless TASK says
# otherwise (resumes if interrupted)
run: install
	WANDB_MODE=$${WANDB_MODE:-offline} $(PY) recipes/curriculum/curriculum.py task=$(TASK)

demo: install
	$(PY) recipes/demo_tasks.py

benchmarks: install
	$(PY) benchmarks/envs.py

clean:
	rm -rf docs/_build outputs
