# Two commands: `make run` and `make test`. Both create .venv from Python >= 3.11 and install the project.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test check lint bench clean

# The fast set: pure cores, the contract, the layer rules; no process, no bus (the rest of tests/ starts real ones).
UNIT := tests/test_architecture.py tests/test_bus_schema.py tests/test_controller.py tests/test_kron.py \
	tests/test_mavlink_core.py tests/test_model.py tests/test_oracle.py tests/test_scenario.py \
	tests/test_value_iteration.py tests/test_roles.py

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "adpdock needs Python >= 3.11; set PYTHON=/path/to/python3.11")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $@

run: $(STAMP)
	$(BIN)/adpdock run docking

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q --durations=15

check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q $(UNIT)

bench: $(STAMP)
	@mkdir -p benchmarks
	$(BIN)/adpdock bench --json > benchmarks/results.json.tmp && mv benchmarks/results.json.tmp benchmarks/results.json
	$(BIN)/adpdock bench --render benchmarks/results.json

clean:
	rm -rf $(VENV) build *.egg-info
