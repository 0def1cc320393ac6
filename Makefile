# The two set-up commands of README.md:
#   make quickstart   create the environment, then run the quickstart study on the embedded default
#   make test         create the environment, then run the test suite
# VENV may point elsewhere (CI keeps one per pyproject.toml hash so it installs only when that changes).

PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
# The stamp names the dependencies and this checkout's path: the editable install must point here.
STAMP := $(VENV)/.installed-$(shell (cat pyproject.toml; echo $(CURDIR)) | cksum | cut -d' ' -f1)

export RAY_USAGE_STATS_ENABLED := 0
export PYTHONUNBUFFERED := 1

.PHONY: install sysdeps quickstart test lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "Python 3.11 is required, found " + sys.version' \
		|| { echo "make: set PYTHON to a Python 3.11 interpreter (PYTHON=/path/to/python3.11 make ...)"; exit 2; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e ".[dev]"
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	rm -f $(VENV)/.installed-*
	touch $@

quickstart: install
	$(BIN)/ablations sweep experiments/quickstart.yaml

# The tests use a real PostgreSQL (the cluster's tracking store) and a real headless Chromium (the report):
# Debian's packages, installed here when missing (as root, as on CI), or named for the user to install.
sysdeps:
	@if [ -x /usr/bin/chromium ] && ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ]; then \
		echo "installing Debian packages the tests need: chromium postgresql"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium postgresql >/dev/null; \
	else \
		echo "make: the tests need Debian's chromium and postgresql: sudo apt-get install chromium postgresql"; exit 2; \
	fi

test: install sysdeps
	$(BIN)/python -m pytest -q

# ruff's lint and its formatter's check, as configured in pyproject.toml (.ci/run runs it before the tests);
# `$(BIN)/ruff format . && $(BIN)/ruff check --fix .` rewrites the tree to pass.
lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# proxy_judge.py reads a finished sweep (python benchmarks/proxy_judge.py SWEEP): run it by hand.
bench: install
	for b in benchmarks/*.py; do [ "$$b" = benchmarks/proxy_judge.py ] && continue; echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs
