# `make test`, `make lint` and `make train` work from a fresh clone: they build .venv
# if it is missing, install, and run. Override the torch pin with
#   make test TORCH_VERSION=2.14.1
PYTHON ?= python3
VENV ?= .venv
TORCH_VERSION ?= 2.13.0
# the README's main job: CRAIL with three REINFORCE learners and the shipped CPG (section 4.3)
MAIN_JOB ?= experiment=cpg eval.episodes=2
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(TORCH_VERSION)
# the exact versions the suite passed with (requirements/lock.txt), as pip constraints; torch comes
# from TORCH_VERSION, so it is left out of them. PIP_CONSTRAINT also reaches pip's build environments.
LOCK := requirements/lock.txt
CONSTRAINTS := $(VENV)/constraints.txt
export TORCH_VERSION

.PHONY: install test lint train clean lock

$(STAMP): pyproject.toml $(LOCK)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	grep -v '^torch==' $(LOCK) > $(CONSTRAINTS)
	PIP_CONSTRAINT=$(CONSTRAINTS) $(PY) -m pip install --quiet --upgrade pip
	PIP_CONSTRAINT=$(CONSTRAINTS) $(PY) -m pip install --quiet "torch==$(TORCH_VERSION)"
	PIP_CONSTRAINT=$(CONSTRAINTS) $(PY) -m pip install --quiet -e ".[dev]"
	$(PY) requirements/lock.py check
	touch $(STAMP)

install: $(STAMP)

# one pytest-xdist worker a core (at most 4); tests marked xdist_group share a worker (the Ray ones, and
# those of a file with a module-scoped fixture). Plain `pytest` runs the same tests in one process.
test: $(STAMP)
	$(PY) requirements/lock.py check
	$(PY) -m pytest -q -n auto --maxprocesses 4 --dist loadgroup

# ruff (pyflakes, pycodestyle, bugbear) on the tree, mypy on the package; settings in pyproject.toml.
# Both run; the target fails if either finds something.
lint: $(STAMP)
	status=0; $(PY) -m ruff check . || status=1; $(PY) -m mypy || status=1; exit $$status

train: $(STAMP)
	$(PY) recipes/train.py $(MAIN_JOB)

# rewrite the lock from what .venv holds now, after a deliberate upgrade (docs/install.md), e.g.
#   .venv/bin/pip install -U mujoco && make test && make lock
lock:
	$(PY) requirements/lock.py write

clean:
	rm -rf $(VENV) *.egg-info
