# The two commands of the README: `make demo` and `make test`. Both create .venv on
# first use and install every part of the stack pinned by requirements/constraints.txt.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PARTS := proto libs/tod-common services/vehicle-sim services/operator-sim services/mitm-proxy services/detector lab cli
PYPROJECTS := $(addsuffix /pyproject.toml,$(PARTS))
ARGS ?=

.PHONY: demo test lint typecheck unit e2e bench install clean certs postgres browser-prometheus native

$(STAMP): $(PYPROJECTS) requirements/constraints.txt requirements/dev.txt | postgres browser-prometheus
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade "pip>=24"
	# torch (+ onnx for its exporter) for training and its tests only (the detector never imports
	# them); torch pinned to the CPU build that lies on disk
	$(BIN)/python -m pip install -q -c requirements/constraints.txt torch==2.13.0 onnx
	$(BIN)/python -m pip install -q -c requirements/constraints.txt -r requirements/dev.txt $(addprefix -e ,$(PARTS))
	touch $(STAMP)

install: $(STAMP) native

# The detector's per-sample core and the messages' authentication compiled with mypyc (tod_common.native; ~1.5 min,
# nothing to do when a build matches its sources; an edited source runs interpreted until rebuilt). Needs a C compiler and Python's
# headers: gcc and python3-dev (Debian packages) are installed when missing. Needs root (or sudo) only then.
native: $(STAMP)
	@if ! command -v cc >/dev/null 2>&1 || ! $(BIN)/python -c "import sys, sysconfig, pathlib; \
		sys.exit(not (pathlib.Path(sysconfig.get_paths()['include']) / 'Python.h').exists())"; then \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y --no-install-recommends \
			gcc libc6-dev python3-dev; \
	fi
	$(BIN)/python -m tod_common.native_build build tod_common tod_detector

# PostgreSQL server binaries for the alert store's contract tests (tests/pg_server.py starts a
# throw-away server with initdb + pg_ctl from /usr/lib/postgresql/<ver>/bin). Debian/Ubuntu package;
# skipped when pg_ctl is already there (or on PATH). Needs root (or sudo) only when it installs.
postgres:
	@if ls /usr/lib/postgresql/*/bin/pg_ctl >/dev/null 2>&1 || command -v pg_ctl >/dev/null 2>&1; then \
		echo "postgres: PostgreSQL found ($$(ls /usr/lib/postgresql/*/bin/pg_ctl 2>/dev/null || command -v pg_ctl))"; \
	else \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y postgresql; \
	fi

# Headless Chromium (the console's browser tests drive it over CDP with playwright, which never downloads a
# browser of its own) and Prometheus + promtool (the real-Prometheus e2e test and `promtool check/test rules`).
# Debian packages; skipped when all three are on PATH. Needs root (or sudo) only when it installs.
browser-prometheus:
	@if command -v chromium >/dev/null 2>&1 && command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1; then \
		echo "browser-prometheus: chromium, prometheus and promtool found"; \
	else \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y --no-install-recommends chromium prometheus; \
	fi

demo: $(STAMP) native
	$(BIN)/tod demo $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python proto/generate.py --check

typecheck: $(STAMP)
	$(BIN)/mypy --strict \
		libs/tod-common/src/tod_common \
		proto/src/tod_proto/keys.py proto/src/tod_proto/codec.py \
		services/vehicle-sim/src/tod_vehicle_sim/physics.py services/vehicle-sim/src/tod_vehicle_sim/params.py \
		services/vehicle-sim/src/tod_vehicle_sim/plant.py services/vehicle-sim/src/tod_vehicle_sim/loop.py \
		services/operator-sim/src/tod_operator_sim/grid.py services/operator-sim/src/tod_operator_sim/mission.py \
		services/operator-sim/src/tod_operator_sim/planner.py services/operator-sim/src/tod_operator_sim/driver.py \
		services/mitm-proxy/src/tod_mitm_proxy/attacks.py services/mitm-proxy/src/tod_mitm_proxy/stealth.py \
		services/mitm-proxy/src/tod_mitm_proxy/relay.py services/mitm-proxy/src/tod_mitm_proxy/specwire.py \
		services/mitm-proxy/src/tod_mitm_proxy/api.py services/mitm-proxy/src/tod_mitm_proxy/service.py \
		proto/src/tod_proto/limits.py \
		lab/src/tod_lab/simulate.py lab/src/tod_lab/paper_protocol.py lab/src/tod_lab/scoring.py \
		lab/src/tod_lab/eval_jobs.py lab/src/tod_lab/eval_replay.py lab/src/tod_lab/eval_metrics.py \
		lab/src/tod_lab/evaluate.py lab/src/tod_lab/eval_attacks.py lab/src/tod_lab/eval_explain.py \
		lab/src/tod_lab/bench_report.py \
		services/detector/src/tod_detector

# The suite runs the compiled modules (TOD_NATIVE=1 refuses anything else); the tests that inject faults by
# replacing a compiled class's method (marked `interpreted`) then run on the interpreted sources.
test: lint typecheck native
	TOD_NATIVE=1 $(BIN)/pytest
	TOD_NATIVE=0 $(BIN)/pytest -m interpreted

# The secrets of deploy/ (see deploy/README.md): TLS / mutual TLS / access-control certificates of the
# Zenoh mesh and the REST bearer tokens (`tod certs generate --tokens`); CERTS_DIR to write elsewhere,
# ARGS for more (e.g. ARGS="--vehicle van-1 --force"). The SecOC key file: `tod keys generate`.
CERTS_DIR ?= deploy/secrets
certs: $(STAMP)
	$(BIN)/tod certs generate --out $(CERTS_DIR) --tokens $(ARGS)

bench: $(STAMP)
	$(BIN)/tod bench physics
	$(BIN)/tod bench relay

clean:
	rm -rf $(VENV)
