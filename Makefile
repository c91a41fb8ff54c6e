# Two entry points: `make run` (console on the simulated robot) and `make test` (everything).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint typecheck pytest bench fuzz clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (Python 3.11+ is required; set PYTHON=...)" >&2; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,camera]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/omniball serve

test: $(STAMP)
	bash .ci/ensure-chromium
	bash .ci/ensure-avr
	$(MAKE) -C firmware avr host sim
	$(BIN)/ruff check planner drivers server web tests bench
	$(BIN)/mypy
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	$(BIN)/python bench/plan_bench.py

# The API against its OpenAPI document, longer than the suite's run (tests/test_contract.py).
fuzz: $(STAMP)
	$(BIN)/python bench/fuzz_api.py --examples 200

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
