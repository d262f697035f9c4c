# apc: the two newcomer commands are `make demo` and `make test`.
#   make help     the targets and the variables of `make sitl`
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo test design codegen bench sitl help clean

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
	$(BIN)/apc codegen build/drone/design.json --out generated/drone
	$(BIN)/python -m firmware_bridge.mock.demo
	@echo "design report: build/drone/report.md"

# Fly the drone controller against a PX4 SITL that is already running (docs/sitl.md says how to
# start one; only one PX4 per machine): PX4's offboard link, UDP 14540 on loopback. Writes
# build/sitl/flight.tlog and beside it flight.steps.npz, flight.summary.json, flight_phase.png
# and flight_signals.png. The C controller is regenerated only when it is older than the
# design file, the code generator, its templates or the virtualenv ($(DRONE_LIB)).
#   make sitl MISSION=hover SCALE=0.5 SITL_ARGS="--controller zero-estimate -v"
MISSION   ?= wind-test
SCALE     ?= 1
SITL_ARGS ?=
DRONE_LIB := generated/drone/libapc.so

sitl: $(DRONE_LIB)
	$(BIN)/apc bridge --connect udpin:127.0.0.1:14540 --design generated/drone \
	    --mission $(MISSION) --duration-scale $(SCALE) --log build/sitl/flight.tlog $(SITL_ARGS)

$(DRONE_LIB): designs/drone.toml $(wildcard apc_codegen/*.py apc_codegen/*/*.py templates/*.j2 templates/*/*.j2) $(STAMP)
	$(BIN)/apc codegen designs/drone.toml --out generated/drone
	touch $@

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
	$(BIN)/python -m firmware_bridge.link_bench --design generated/drone --out build/link-bench

# ruff first (the lint rules are in pyproject.toml). pytest exits 5 when it collected nothing;
# that must fail, and it does (non-zero).
# In a loopback-only network namespace where the machine allows it (tests/isolated.sh).
test: setup
	$(BIN)/ruff check .
	sh tests/isolated.sh $(BIN)/python -m pytest -q

help:
	@echo "make demo      venv, certify the drone design, generate its C, fly the mocked vehicle"
	@echo "make test      the test suite (in a loopback-only network namespace where possible;"
	@echo "               the PX4 tests skip without ../shared/px4-sitl or \$$APC_PX4_SITL)"
	@echo "make design    certify both reference designs into build/"
	@echo "make codegen   generate and build both controllers into generated/"
	@echo "make bench     time the drone's generated C against the peer solvers (build/bench)"
	@echo "make sitl      fly against a running PX4 SITL (docs/sitl.md) into build/sitl/"
	@echo "               MISSION=$(MISSION) (hover, wind-test, bungee-test or a file)"
	@echo "               SCALE=$(SCALE) (factor on every hold)  SITL_ARGS= (more apc bridge options)"
	@echo "make clean     remove build/ and the virtualenv"

clean:
	rm -rf build $(VENV)
