# Two entry points (see README): `make run` and `make test`. Both create or reuse .venv.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt

.PHONY: run test wheel venv install-runtime install-all clean

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check --upgrade pip

# Stamps make re-runs fast; they depend on the files that define what is installed.
$(VENV)/.runtime-installed: $(VENV)/bin/python pyproject.toml constraints.txt
	$(PIP) -e .
	touch $@

$(VENV)/.all-installed: $(VENV)/bin/python pyproject.toml constraints.txt
	$(PIP) -e ".[train,dev,openvino]"
	touch $(VENV)/.runtime-installed $@

install-runtime: $(VENV)/.runtime-installed
install-all: $(VENV)/.all-installed

# System tools the tests use: systemd-analyze checks the unit offline. Installed only when missing
# and we are root (CI containers); otherwise a note, and tests/test_systemd_unit.py says what to do.
$(VENV)/.system-deps: $(VENV)/bin/python
	@if command -v systemd-analyze >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends systemd; \
	else echo "note: systemd-analyze is missing (install the systemd package) - the unit tests will say so"; fi
	@if command -v systemd-analyze >/dev/null; then touch $@; fi

# Chromium for the crew page's browser test (tests/test_dashboards.py), the same way: installed when
# missing and we are root, else a note; the test skips and says why when /usr/bin/chromium is absent.
$(VENV)/.browser-deps: $(VENV)/bin/python
	@if [ -x /usr/bin/chromium ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium; \
	else echo "note: chromium is missing (apt-get install chromium) - the crew page browser test will skip"; fi
	@if [ -x /usr/bin/chromium ]; then touch $@; fi

run: install-runtime
	$(VENV)/bin/usv-edge run

test: install-all $(VENV)/.system-deps $(VENV)/.browser-deps
	$(PY) -m pytest -q --durations=20

# The installable package (runtime and training, no dependencies inside) for `pip install dist/...whl`
# or deploy/install.sh; pip fetches the build backend (setuptools) from the package index.
wheel: $(VENV)/bin/python
	$(PY) -m pip wheel --quiet --disable-pip-version-check --no-deps -w dist .

clean:
	rm -rf $(VENV) .pytest_cache
