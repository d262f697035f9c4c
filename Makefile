# apc: the two newcomer commands are `make demo` and `make test`.
#   make help     the targets and the variables of `make sitl`
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo test design codegen bench results sitl help clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,bench,mocap]'
	$(BIN)/python -m apc_codegen.emit.fetch_daqp
	touch $(STAMP)

# The main job: certify and generate the drone controller, fly the mocked vehicle through the
# bridge (a shortened wind test over UDP on 127.0.0.1), write plots, the log and a summary.
demo: setup
	$(BIN)/apc design designs/drone.toml --out build/drone
	$(BIN)/apc codegen build/drone/design.json --out generated/drone
	$(BIN)/python -m firmware_bridge.mock.demo
	@echo "design report: build/drone/report.md"

# Fly the drone controller against PX4 SITL, which it starts itself (../shared/px4-sitl, or
# $$APC_PX4_SITL, or the SITL build of a PX4-Autopilot checkout in $$PX4_DIR) and stops by its
# PID: the mocap rig (RIG=mocap, EKF2 on the poses the bridge forwards) or PX4 SIH's own GPS
# setup (RIG=gps). Writes build/sitl/flight.tlog and beside it flight.steps.npz,
# flight.summary.json (per hold, figures on SIH's ground truth too), flight_phase.png,
# flight_signals.png and flight_timing.png. The C controller is regenerated only when it is
# older than the design file, the code generator, its templates or the virtualenv ($(DRONE_LIB)).
#   make sitl MISSION=hover SCALE=0.5 RIG=gps SITL_ARGS="--controller zero-estimate -v"
MISSION   ?= wind-test
SCALE     ?= 1
RIG       ?= mocap
SITL_ARGS ?=
DRONE_LIB := generated/drone/libapc.so

sitl: $(DRONE_LIB)
	$(BIN)/python -m firmware_bridge.tools.px4_sitl fly --rig $(RIG) -- \
	    --connect udpin:127.0.0.1:14540 --controller-folder generated/drone --mission $(MISSION) \
	    --duration-scale $(SCALE) --log build/sitl/flight.tlog $(SITL_ARGS)

$(DRONE_LIB): designs/drone.toml designs/drone.sets.toml $(wildcard apc_codegen/*.py apc_codegen/*/*.py templates/*.j2 templates/*/*.j2) $(STAMP)
	$(BIN)/apc codegen designs/drone.toml --out generated/drone
	touch $@

design: setup
	$(BIN)/apc design designs/paper_example.toml --out build/paper_example
	$(BIN)/apc design designs/drone.toml --out build/drone

# Both reference designs into generated/<design>/ (OSQP sources are produced here, not committed).
codegen: setup
	$(BIN)/apc codegen designs/paper_example.toml --out generated/paper_example
	$(BIN)/apc codegen designs/drone.toml --out generated/drone

# Timing evidence into build/bench/<run>/ (bench.json, histogram.png; link-bench.json), then
# docs/benchmarks.md from that JSON alone (python -m apc_codegen.bench.markdown): the drone's C
# with DAQP (10^4 steps; the peer solvers on 2000, 10^4 would take them minutes), with OSQP, the
# paper example with DAQP, both designs on the Cortex-M4F under QEMU (only when
# arm-none-eabi-gcc and qemu-system-arm are installed) and the bridge's loop under a datagram
# flood. The other backend and the targets are generated from the design artifacts of
# generated/ into build/bench/src/. About 10 minutes; run it on an idle machine.
# AGAINST=FOLDER: another generated folder of the drone (e.g. an older apc's code of the same
# design), timed in the peers' rounds alternating with generated/drone on the same trajectory.
#   make bench AGAINST=build/bench/src/drone-daqp-update AGAINST_NOTE="the same design ..."
# (AGAINST_NOTE, how that folder was made, goes into the page's commands).
BENCH     := build/bench
AGAINST   ?=
AGAINST_NOTE ?=
HAVE_ARM  := $(and $(shell command -v arm-none-eabi-gcc),$(shell command -v qemu-system-arm))
B_DAQP    = $(BIN)/apc bench generated/drone --steps 10000 --out $(BENCH)/drone-daqp
B_PEERS   = $(BIN)/apc bench generated/drone --steps 2000 --peers $(if $(AGAINST),--against \
            $(AGAINST)) --out $(BENCH)/drone-peers
B_OSQP_C  = $(BIN)/apc codegen generated/drone --backend osqp --out $(BENCH)/src/drone-osqp
B_OSQP    = $(BIN)/apc bench $(BENCH)/src/drone-osqp --steps 10000 --out $(BENCH)/drone-osqp
B_PAPER   = $(BIN)/apc bench generated/paper_example --steps 10000 --out $(BENCH)/paper_example-daqp
B_M4F_C   = $(BIN)/apc codegen generated/drone --target cortex-m4f --out $(BENCH)/src/drone-m4f
B_M4F     = $(BIN)/apc bench $(BENCH)/src/drone-m4f --steps 2000 --out $(BENCH)/drone-m4f
B_PM4F_C  = $(BIN)/apc codegen generated/paper_example --target cortex-m4f \
            --out $(BENCH)/src/paper_example-m4f
B_PM4F    = $(BIN)/apc bench $(BENCH)/src/paper_example-m4f --steps 2000 \
            --out $(BENCH)/paper_example-m4f
B_LINK    = $(BIN)/python -m firmware_bridge.link_bench --controller-folder generated/drone --out $(BENCH)/link
B_RUNS    = B_DAQP B_PEERS B_OSQP_C B_OSQP B_PAPER \
            $(if $(HAVE_ARM),B_M4F_C B_M4F B_PM4F_C B_PM4F) B_LINK
B_DIRS    = drone-daqp drone-peers drone-osqp paper_example-daqp \
            $(if $(HAVE_ARM),drone-m4f paper_example-m4f) link
B_FIGURES = drone-daqp drone-osqp $(if $(HAVE_ARM),drone-m4f)

bench: codegen
	$(B_DAQP)
	$(B_PEERS)
	$(B_OSQP_C)
	$(B_OSQP)
	$(B_PAPER)
ifneq ($(HAVE_ARM),)
	$(B_M4F_C)
	$(B_M4F)
	$(B_PM4F_C)
	$(B_PM4F)
else
	@echo "make bench: no arm-none-eabi-gcc or qemu-system-arm, the Cortex-M4F runs are skipped"
endif
	$(B_LINK)
	$(BIN)/python -m apc_codegen.bench.markdown $(addprefix $(BENCH)/,$(B_DIRS)) \
	    --out docs/benchmarks.md --command 'make codegen' \
	    $(if $(AGAINST_NOTE),--command '# $(AGAINST): $(AGAINST_NOTE)') \
	    $(foreach v,$(B_RUNS),--command '$(strip $($(v)))') \
	    $(addprefix --figure $(BENCH)/,$(B_FIGURES))

# APC beside the offset-free baselines, measured into docs/controllers.json (the named
# scenarios of `apc sim`, safety campaigns of `apc campaign` on both designs, certified afresh
# from their files; the campaigns' own output goes to build/controllers/), then
# docs/controllers.md from that JSON alone. Under an hour on 2 cores; run it on an idle machine.
results: setup
	$(BIN)/python -m apc_codegen.scale.results measure --out docs/controllers.json
	$(BIN)/python -m apc_codegen.scale.results page docs/controllers.json > docs/controllers.md

# ruff first (the lint rules are in pyproject.toml). pytest exits 5 when it collected nothing;
# that must fail, and it does (non-zero).
# In a loopback-only network namespace where the machine allows it (tests/isolated.sh). DAQP's
# C sources come from its PyPI source distribution into ~/.cache/apc (make setup fetches them;
# code generation reads only that cache); inside the namespace the registry is out of reach,
# so a cache emptied since the setup is filled again first, here (nothing is fetched otherwise).
test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m apc_codegen.emit.fetch_daqp
	sh tests/isolated.sh $(BIN)/python -m pytest -q --durations=25

help:
	@echo "make demo      venv, certify the drone design, generate its C, fly the mocked vehicle"
	@echo "make test      the test suite (in a loopback-only network namespace where possible;"
	@echo "               the PX4 tests skip without ../shared/px4-sitl or \$$APC_PX4_SITL)"
	@echo "make design    certify both reference designs into build/"
	@echo "make codegen   generate and build both controllers into generated/"
	@echo "make bench     time the generated C (host, peers, Cortex-M4F) and the bridge under a"
	@echo "               flood into build/bench/, write docs/benchmarks.md (about 10 minutes)"
	@echo "make results   APC beside the baselines (closed loops, safety campaigns) into"
	@echo "               docs/controllers.json, write docs/controllers.md (under an hour)"
	@echo "make sitl      start PX4 SITL, fly it, stop it (docs/sitl.md) into build/sitl/"
	@echo "               MISSION=$(MISSION) (hover, wind-test, bungee-test or a file)"
	@echo "               SCALE=$(SCALE) (factor on every hold)  RIG=$(RIG) (mocap or gps)"
	@echo "               SITL_ARGS= (more apc bridge options)"
	@echo "make clean     remove build/ and the virtualenv"

clean:
	rm -rf build $(VENV)
