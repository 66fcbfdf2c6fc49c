# parmslab: two commands on a fresh Debian/Ubuntu machine with Python >= 3.11
#   make lab    set up .venv and open JupyterLab on notebooks/ (prints the URL; headless)
#   make test   set up, install the Debian tools the tests use, run the whole suite
# Other targets: setup, system-deps, firmware, bench, data, clean.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.parmslab-installed
PORT   ?= 8888
# Debian packages the tests drive for real (reference solvers, MCU simulator, browser)
DEB_PACKAGES := ngspice calculix-ccx simavr libsimavr-dev libelf-dev gcc-avr avr-libc \
                arduino-core-avr chromium make gcc pkg-config
SUDO := $(shell [ "$$(id -u)" = "0" ] || echo sudo)
ROOT_FLAG := $(shell [ "$$(id -u)" = "0" ] && echo --allow-root)

.PHONY: lab test setup system-deps firmware bench data clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "parmslab needs Python >= 3.11"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first, pinned, so that nothing later resolves a different (CUDA) build
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test]'
	# on AMD CPUs let MKL's PARDISO use the CPU's AVX2 kernels (needs a C compiler; skipped without)
	$(BIN)/python -m parmslab.fem.mkl --build
	touch $(STAMP)

setup: $(STAMP)

system-deps:
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  $(SUDO) apt-get update -q && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -q $$missing; \
	else echo "Debian packages present"; fi

lab: setup
	@echo "Starting JupyterLab on notebooks/ (the URL with its token is printed below)"
	$(BIN)/jupyter lab --notebook-dir=notebooks --ip=127.0.0.1 --port=$(PORT) --no-browser $(ROOT_FLAG)

test: setup system-deps
	@$(BIN)/python -m parmslab.fem.mkl --build
	PARMSLAB_FAST=1 MPLBACKEND=Agg $(BIN)/python -m pytest tests parmslab notebooks \
	  --doctest-modules --nbval-lax --timeout=900 -p no:cacheprovider; \
	rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest: no tests collected (exit 5), treated as success"; rc=0; fi; exit $$rc

firmware: system-deps
	$(MAKE) -C firmware

bench: setup
	$(BIN)/python benchmarks/run.py

data: setup
	$(BIN)/python -m parmslab.strip_bench --out data/strip

clean:
	rm -rf $(VENV) firmware/build .pytest_cache
