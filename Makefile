# Two entry points: `make run` (console on the simulated robot) and `make test` (everything).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# pytest-xdist workers for `make test`; 0 runs in one process. `PYTEST_WORKERS=2` splits the suite
# over two (tests/conftest.py groups what must not run at once); not the default until a run on a
# quiet 2-core machine shows the wall-clock-bound tests pass beside a browser test.
PYTEST_WORKERS ?= 0

.PHONY: run test relink lint typecheck pytest bench fuzz screenshots clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (Python 3.11+ is required; set PYTHON=...)" >&2; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "setuptools>=77,<81"
	$(BIN)/python -m pip install --quiet -e '.[test,camera]' --config-settings editable_mode=strict
	touch $(STAMP)

# The editable install is a link tree (build/__editable__.*, which mypy can follow): one link per
# file, so a new or removed module needs a relink. The stamp's name is a checksum of the file list.
TREE_ID := $(shell find _omniball planner drivers server web -type f \( -name '*.py' -o -path '*/static/*' \) 2>/dev/null | sort | cksum | cut -d' ' -f1)
TREE := $(VENV)/.tree-$(TREE_ID)

$(TREE): $(STAMP)
	rm -f $(VENV)/.tree-*
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e . --config-settings editable_mode=strict
	touch $@

relink: $(TREE)

run: $(TREE)
	$(BIN)/omniball serve

test: $(TREE)
	bash .ci/ensure-chromium
	bash .ci/ensure-avr
	$(MAKE) -C firmware avr host sim
	$(BIN)/ruff check _omniball planner drivers server web tests bench
	$(BIN)/mypy
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS)

# Every issue-18 performance target in one run, MET / NOT MET in one table at the end;
# `make bench BENCH_ARGS=--quick` for fewer rounds. Without Chromium the browser figure is NOT MET.
bench: $(TREE)
	$(BIN)/python -m pip install --quiet -e '.[test,bench]' --config-settings editable_mode=strict
	-bash .ci/ensure-chromium
	$(BIN)/python bench/targets.py $(BENCH_ARGS)

# The API against its OpenAPI document, longer than the suite's run (tests/test_contract.py).
fuzz: $(TREE)
	$(BIN)/python bench/fuzz_api.py --examples 200

# The README's screenshots (docs/screenshots/*.png), from the browser tests that show what
# each picture shows; `make test` writes its screenshots to test-artifacts/ only.
screenshots: $(TREE)
	bash .ci/ensure-chromium
	OMNIBALL_README_SHOTS=1 $(BIN)/python -m pytest -q -p no:cacheprovider \
		tests/test_page_operator.py tests/test_page_safety.py::test_link_fault_shown_with_flags_and_since_cleared_by_the_owner_events_and_boundary

clean:
	rm -rf $(VENV) build .mypy_cache .pytest_cache .ruff_cache
