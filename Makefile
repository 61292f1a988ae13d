# make demo : install everything, then run the main job on the synthetic default
# make test : install everything, then run the tests
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
APT_PKGS := libceres-dev libeigen3-dev

.PHONY: demo test install system bench clean dev

system:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  $(SUDO) apt-get update && $(SUDO) apt-get install -y --no-install-recommends $$missing; \
	fi

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

install: system $(BIN)/python
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q ".[test,onnx]"

test: install
	$(BIN)/python -m pytest -q tests

# make demo SYSTEM=stereo18 OBJECT=mug_0: another system (parallel mono stereo18 stereo34) or object (bottle_0 mug_0)
demo: install
	$(BIN)/python -m mvpvnet.demo $(if $(SYSTEM),--system $(SYSTEM)) $(if $(OBJECT),--object $(OBJECT))

bench: install
	$(BIN)/python -m pip install -q ".[bench]"
	$(BIN)/python benchmarks/bench_pnp.py

clean:
	rm -rf build dist *.egg-info

# Developer build: compile the extension in place (python/mvpvnet/_mvpnp*.so) for PYTHONPATH=python.
dev: system $(BIN)/python
	$(BIN)/python -m pip install -q pybind11
	cmake -S . -B build/dev -DCMAKE_BUILD_TYPE=Release -DPython_EXECUTABLE=$(abspath $(BIN)/python) \
	  -Dpybind11_DIR=$$($(BIN)/python -m pybind11 --cmakedir) >/dev/null
	cmake --build build/dev -j2
	@# replace atomically: a running process may have the old file mapped
	for f in build/dev/_mvpnp*.so; do cp $$f python/mvpvnet/.$$(basename $$f).tmp && mv -f python/mvpvnet/.$$(basename $$f).tmp python/mvpvnet/$$(basename $$f); done
