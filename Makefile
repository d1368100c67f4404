# Every target creates the virtual environment it needs; nothing else is installed by hand.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench numbers venv clean chromium mutate mutate-engine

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

# Mutation testing (docs/mutation.md): mutmut, one worker, in a copy under out/mutate/NAME.
# `make mutate` mutates design, law and prediction; `make mutate-engine` the engine's Python
# side and the kernel generator (test_engine.py). MUTANTS selects, e.g. 'cascade_ilc.law*'.
# numba compiles engine._run_batches from its own source, which mutmut cannot wrap: the copy
# marks it not to mutate. Kernels are cached in the copy, not in the user's cache.
MUTANTS ?=
MUTATE_ENGINE := 's|^only_mutate = .*|only_mutate = ["*cascade_ilc/engine/*.py", "*cascade_ilc/_kernels.py"]|; \
	s|^pytest_add_cli_args_test_selection = .*|pytest_add_cli_args_test_selection = ["tests/test_engine.py"]|; \
	s|^disable_mutation_types = .*|disable_mutation_types = []|'
mutate: MUTATE_AS := core
mutate: MUTATE_SED := ''
mutate-engine: MUTATE_AS := engine
mutate-engine: MUTATE_SED := $(MUTATE_ENGINE)
# mutants fork from a process whose kernels were compiled unmutated: forget them per run
mutate: MUTATE_EXTRA := true
mutate-engine: MUTATE_EXTRA := printf '%s\n' 'import pytest' '' '' \
	'@pytest.fixture(autouse=True, scope="session")' 'def _fresh_kernels():' \
	'    from cascade_ilc import _kernels' '    from cascade_ilc.engine import _flat' '' \
	'    for cache in (_kernels._LOADED, _kernels._FAILED, _flat._PLANTS):' \
	'        cache.clear()' > tests/conftest.py
mutate mutate-engine: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[mutation]'
	mkdir -p out/mutate/$(MUTATE_AS) && cd out/mutate/$(MUTATE_AS) && rm -rf src tests && \
		cp -a ../../../src ../../../tests ../../../pyproject.toml . && \
		sed -i -e $(MUTATE_SED) pyproject.toml && $(MUTATE_EXTRA) && \
		sed -i -e '/^def _run_batches(/i # pragma: no mutate start' \
			-e '/^_KERNEL: Any = None/i # pragma: no mutate end' src/cascade_ilc/engine/_compiled.py && \
		{ CASCADE_ILC_KERNELS=$$PWD/kernels $(abspath $(BIN))/mutmut run --max-children 1 \
			$(MUTANTS) > run.log 2>&1 || true; } && \
		$(abspath $(BIN))/mutmut results --all true > results.txt
	@awk -F': ' '{ split($$1, p, "."); m = p[2]; seen[m] = 1; n[m]++; c[m, $$2]++ } \
		END { printf "%-12s %7s %8s %7s %8s %7s %6s\n", "module", "killed", "survived", \
		"timeout", "no tests", "other", "total"; for (m in seen) printf \
		"%-12s %7d %8d %7d %8d %7d %6d\n", m, c[m, "killed"], c[m, "survived"], \
		c[m, "timeout"], c[m, "no tests"], n[m] - c[m, "killed"] - c[m, "survived"] - \
		c[m, "timeout"] - c[m, "no tests"], n[m] }' out/mutate/$(MUTATE_AS)/results.txt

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
