# apc: the two newcomer commands are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo test design codegen bench sitl clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,bench]'
	touch $(STAMP)

# The main job: certify and generate the drone controller, fly the mocked vehicle through the
# bridge (a shortened wind test over UDP on 127.0.0.1), write plots, the log and a summary.
demo: setup
	$(BIN)/apc design designs/drone.toml --out build/drone
	$(BIN)/apc codegen designs/drone.toml --out generated/drone
	$(BIN)/python -m firmware_bridge.demo
	@echo "design report: build/drone/report.md"

# Against a PX4 SITL the user started (docs/sitl.md): its offboard UDP port 14540.
sitl: codegen
	$(BIN)/apc bridge --connect udpin:127.0.0.1:14540 --design generated/drone --mission hover

design: setup
	$(BIN)/apc design designs/paper_example.toml --out build/paper_example
	$(BIN)/apc design designs/drone.toml --out build/drone

# Both reference designs into generated/<design>/ (OSQP sources are produced here, not committed).
codegen: setup
	$(BIN)/apc codegen designs/paper_example.toml --out generated/paper_example
	$(BIN)/apc codegen designs/drone.toml --out generated/drone

# Timing evidence: per-module histogram of the drone's generated C and the peers (JSON + PNG).
bench: codegen
	$(BIN)/apc bench generated/drone --steps 10000 --peers --out build/bench

# pytest exits 5 when it collected nothing; that must fail, and it does (non-zero).
# In a loopback-only network namespace where the machine allows it (tests/isolated.sh).
test: setup
	sh tests/isolated.sh $(BIN)/python -m pytest -q

clean:
	rm -rf build $(VENV)
