# Two entry points for a fresh machine: `make demo` and `make test`.
# Each creates .venv (once, and again when pyproject.toml changes) and installs the
# package with PoCL from PyPI, so nothing else needs typing.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
EXTRAS ?= pocl,test,service,cluster,analysis,vtk,dev
STAMP  := $(VENV)/.installed
DEMO   ?= demo
PYTEST_ARGS ?=

.PHONY: demo test test-fast lint clean sysdeps

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "avrcl needs Python 3.11 or newer"'
	bash tools/system-deps.sh venv
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip "setuptools>=68" wheel
	$(BIN)/python -m pip install --quiet -e '.[$(EXTRAS)]'
	@# Bytecode now: an editable install leaves none, and where PYTHONDONTWRITEBYTECODE is
	@# set (many container images) every avrcl process compiled ~90 modules (~0.2 s) anew.
	$(BIN)/python -m compileall -q avrcl service
	@touch $@

# Generate the built-in demo scene, preprocess it on the OpenCL device, render a preview.
demo: $(STAMP)
	$(BIN)/avrcl devices
	$(BIN)/avrcl generate spirals -n 100000 --seed 1 --scalars -o $(DEMO)/spirals.npy
	$(BIN)/avrcl preprocess $(DEMO)/spirals.npy --scene spirals -o $(DEMO)/spirals.avr
	$(BIN)/avrcl info $(DEMO)/spirals.avr
	$(BIN)/avrcl render $(DEMO)/spirals.avr -o $(DEMO)/spirals.png
	$(BIN)/avrcl preprocess $(DEMO)/spirals.npy --scene spirals --color scalar:speed:viridis -o $(DEMO)/spirals-speed.avr
	$(BIN)/avrcl render $(DEMO)/spirals-speed.avr -o $(DEMO)/spirals-speed.png
	@echo "demo images: $(DEMO)/spirals.png (the scene's materials), $(DEMO)/spirals-speed.png (coloured by flow speed)"

# System tools the tests drive (Chromium, systemd-analyze); apt-get when root.
sysdeps:
	bash tools/system-deps.sh

# The whole test suite, slow tests included.
test: $(STAMP) sysdeps
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# The quick loop while developing.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check avrcl service tests benchmarks

clean:
	rm -rf $(VENV) $(DEMO) build dist *.egg-info
