# dualbeacon: two commands to set up and run.
#   make run    build .venv, install, run the main job (SITL of the default scenario)
#   make test   build .venv, install, run the test suite
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SCENARIO ?= scenarios/paper/first_order_undirected.yaml
OUT     ?= runs/latest

.PHONY: venv run sim test bench test-vcan clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/dualbeacon sitl $(SCENARIO) --out $(OUT)
	$(BIN)/dualbeacon report $(OUT)

sim: $(STAMP)
	$(BIN)/dualbeacon sim $(SCENARIO) --out $(OUT)
	$(BIN)/dualbeacon report $(OUT)

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python -m tools.bench

# The QEMU guest runs under TCG (emulated CPU): its SITL step is a short lockstep run of the 2-car
# position-sync scenario, enough to prove SocketCAN end to end (candump + cantools decode, bit-exact
# against `dualbeacon sim`) within CI's 5-minute budget. `dualbeacon vcan test` takes longer runs.
VCAN_ARGS ?= --scenario scenarios/paper/position_sync.yaml --duration 1 --converge-ratio 0.6
test-vcan: $(STAMP)
	$(BIN)/dualbeacon vcan test $(VCAN_ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache
