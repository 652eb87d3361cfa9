# dualbeacon: two commands to set up and run.
#   make run    build .venv, install, run the main job (SITL of the default scenario)
#   make test   build .venv, install, run the test suite
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SCENARIO ?= scenarios/paper/first_order_undirected.yaml
OUT     ?= runs/latest

.PHONY: venv run sim test lint bench test-vcan clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[desktop,dev]'
	touch $(STAMP)

venv: $(STAMP)

# sitl exits 1 when a claim fails and 3 when a process died unasked; the report is printed either way
run: $(STAMP)
	@rc=0; $(BIN)/dualbeacon sitl $(SCENARIO) --out $(OUT) || rc=$$?; \
	  if [ -f $(OUT)/run.mcap ]; then $(BIN)/dualbeacon report $(OUT) || true; fi; exit $$rc

sim: $(STAMP)
	$(BIN)/dualbeacon sim $(SCENARIO) --out $(OUT)
	$(BIN)/dualbeacon report $(OUT)

# The wheels a car's install needs, fetched once (from pip's cache when it has them), so that the
# firmware-alone test installs a car's tree inside the test session, which has no network.
WHEELS  := $(VENV)/wheelhouse
$(WHEELS)/.done: pyproject.toml $(STAMP)
	$(BIN)/pip download -q -d $(WHEELS) setuptools wheel $$($(BIN)/python tests/car_tree.py --requirements) \
	  && touch $@ || echo "no wheelhouse (offline?): tests/test_car_install.py will skip"

lint: $(STAMP)
	$(BIN)/lint-imports

test: $(STAMP) $(WHEELS)/.done lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python -m tools.bench

# The QEMU guest runs under TCG (an emulated CPU, since KVM hangs on these machines). `make test-vcan`
# (run by CI after `make test`) runs, on the guest's real vcan0, the bus back-to-back suite, the safety
# checks and a 3 s lockstep SITL of the default scenario (candump + cantools decode, bit-exact against
# `dualbeacon sim`, the formation converging): about 3 minutes on a quiet 2-core machine (docs/vcan.md).
test-vcan: $(STAMP)
	$(BIN)/dualbeacon vcan test

clean:
	rm -rf $(VENV) runs .pytest_cache
