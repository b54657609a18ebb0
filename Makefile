# dexbridge: two commands.
#   make demo   the main job on embedded defaults
#   make test   the whole test suite (what CI runs)
# Each installs what it needs on a fresh Debian machine first.

SHELL := /bin/bash
VENV := build/venv
PY := $(VENV)/bin/python
CARGO ?= cargo

.PHONY: demo test deps sysdeps pydeps fmt lint reliability

demo: sysdeps
	$(CARGO) build --release --bin dexbridge
	./target/release/dexbridge demo

test: sysdeps pydeps
	$(CARGO) test --workspace --no-fail-fast
	$(CARGO) clippy --workspace --all-targets -- -D warnings
	$(CARGO) fmt --all -- --check

deps: sysdeps pydeps

# Refreshes BENCHMARKS.md's Reliability section: the fault tests with larger loops.
reliability: sysdeps pydeps
	python3 bench/reliability.py 200

# C libraries for the -sys crates (HDF5), installed through apt when missing.
sysdeps:
	@if ! pkg-config --exists hdf5 2>/dev/null; then \
		echo "installing libhdf5-dev and pkg-config (apt-get)"; \
		if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq libhdf5-dev pkg-config; \
	fi
	@command -v tmux >/dev/null 2>&1 || { \
		if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
		DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq tmux || echo "tmux unavailable: the TUI terminal test will be skipped"; }

# Python packages the interop tests use, in a venv inside the ignored build folder,
# and lerobot's (requirements-lerobot.txt) in a venv cached per machine.
LEROBOT_VENV ?= $(HOME)/.cache/dexbridge/lerobot-0.4.4
pydeps: $(VENV)/.installed $(LEROBOT_VENV)/.installed

$(VENV)/.installed: requirements-test.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements-test.txt
	touch $@

$(LEROBOT_VENV)/.installed: requirements-lerobot.txt
	python3 -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install -q --upgrade pip
	$(LEROBOT_VENV)/bin/python -m pip install -q -r requirements-lerobot.txt
	touch $@

fmt:
	$(CARGO) fmt --all

lint:
	$(CARGO) clippy --workspace --all-targets -- -D warnings
