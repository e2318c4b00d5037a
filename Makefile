# Two commands: `make run` and `make test`. Both create .venv from Python >= 3.11 and install the project: with uv
# (from PyPI), which installed it here in 18.5 s where pip took 44 s. --compile-bytecode as pip does: this machine
# sets PYTHONDONTWRITEBYTECODE, so without it every process compiled numpy, scipy and zenoh's wrappers afresh (a
# fresh clone's make test took 783 s instead of ~690). --system-certs: the machine's certificate store, as pip's own
# configuration gives it; with uv's bundled roots alone and SSL_CERT_FILE unset, PyPI failed here ("invalid peer
# certificate: UnknownIssuer").
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test check lint bench clean

# tests/unit: pure cores, the contract, the layer rules, no process and no bus (make check); tests/flight: whole
# flights in one process; tests/bus: real processes on real Zenoh, the CLI, the ground tool.

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "adpdock needs Python >= 3.11; set PYTHON=/path/to/python3.11")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet 'uv>=0.13' \
		&& $(BIN)/uv pip install --quiet --system-certs --compile-bytecode --python $(BIN)/python -e '.[test]' \
		|| $(BIN)/python -m pip install --quiet -e '.[test]'  # uv's error stays on screen; pip is slower, not worse
	@touch $@

# The project's own bytecode, compiled before a run for the same reason (0.1 s of CPU a process importing the
# launcher and three services' nodes, here; a stale file is compiled again, a fresh one is kept)
COMPILE := $(BIN)/python -m compileall -q numerics bus_schema sim_bridge services deploy tests

run: $(STAMP)
	@$(COMPILE) > /dev/null
	$(BIN)/adpdock run docking

# Two workers for everything that runs in lockstep or in one process (its timing is simulated), test by test; the
# files whose fixture several tests share are each one xdist_group, so it is built once. Then the tests with
# wall-clock deadlines (marked realtime) alone, one at a time: two at a time, the fresh-clone run counted 245 deadline
# misses where a 2 s delay makes 200 (the test allows 210).
test: $(STAMP)
	$(BIN)/ruff check .
	@$(COMPILE) > /dev/null
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m "not realtime" --durations=15
	$(BIN)/python -m pytest -q -m realtime --durations=5

check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q tests/unit

bench: $(STAMP)
	@mkdir -p benchmarks
	$(BIN)/adpdock bench --json > benchmarks/results.json.tmp && mv benchmarks/results.json.tmp benchmarks/results.json
	$(BIN)/adpdock bench --render benchmarks/results.json

clean:
	rm -rf $(VENV) build *.egg-info
