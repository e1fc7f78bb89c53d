# Two entry points (see README): `make run` and `make test`. Both create or reuse .venv.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt

.PHONY: run test venv install-runtime install-all clean

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check --upgrade pip

# Stamps make re-runs fast; they depend on the files that define what is installed.
$(VENV)/.runtime-installed: $(VENV)/bin/python pyproject.toml constraints.txt
	$(PIP) -e .
	touch $@

$(VENV)/.all-installed: $(VENV)/bin/python pyproject.toml constraints.txt
	$(PIP) -e ".[train,dev]"
	touch $(VENV)/.runtime-installed $@

install-runtime: $(VENV)/.runtime-installed
install-all: $(VENV)/.all-installed

run: install-runtime
	$(VENV)/bin/usv-edge run

test: install-all
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) .pytest_cache
