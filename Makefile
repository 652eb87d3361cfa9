# dualbeacon: two commands to set up and run.
#   make run    build .venv, install, run the main job (SITL of the default scenario)
#   make test   build .venv, install, run the test suite
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SCENARIO ?= scenarios/paper/first_order_undirected.yaml
OUT     ?= runs/latest

.PHONY: venv run sim test bench test-vcan test-vcan-sitl clean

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

# The QEMU guest runs under TCG (an emulated CPU, since KVM hangs on these machines). `make test-vcan`
# (run by CI after `make test`) runs the bus back-to-back suite and the safety checks on the guest's real
# vcan0 in about two minutes. The lockstep SITL on vcan0 is `make test-vcan-sitl`: under TCG the SITL's
# processes take minutes just to start, far over CI's 5-minute budget for the VM stage (docs/vcan.md).
test-vcan: $(STAMP)
	$(BIN)/dualbeacon vcan test --only bus --only safety

test-vcan-sitl: $(STAMP)
	$(BIN)/dualbeacon vcan test --only sitl --timeout 1500 --scenario scenarios/paper/position_sync.yaml \
	    --duration 1 --converge-ratio 0.6

clean:
	rm -rf $(VENV) runs .pytest_cache
