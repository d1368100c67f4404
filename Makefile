# Every target creates the virtual environment it needs; nothing else is installed by hand.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench numbers venv clean chromium

demo: $(STAMP)
	$(BIN)/cascade-ilc reproduce --out out/paper

test: $(STAMP) chromium
	$(BIN)/ruff check src tests
	$(BIN)/ruff format --check src tests
	$(BIN)/python -m pytest -q

# The dashboard's browser test drives Debian's chromium (Playwright cannot download its own
# browser here). Installed when missing; if that fails, the test skips and says why.
chromium:
	@test -x /usr/bin/chromium || { apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } || \
		echo "chromium could not be installed: the dashboard's browser test will skip"

# Benchmarks (not part of the tests): prints the tables, writes out/bench.json.
bench: $(STAMP)
	$(BIN)/python bench/run.py

# The numbers README.md and docs/*.md quote, recomputed (slow groups too: a few minutes);
# fails if one is stale. `python docs/make_numbers.py` rewrites them.
numbers: $(STAMP)
	$(BIN)/python docs/make_numbers.py --check

lint: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/ruff format --check src tests

venv: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "cascade-ilc needs Python >= 3.11, found " + sys.version.split()[0])'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,control]'
	touch $(STAMP)

clean:
	rm -rf $(VENV) out build dist src/*.egg-info .pytest_cache .ruff_cache .hypothesis
