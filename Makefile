# pcal: `make test` and `make demo` set everything up on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.pcal-installed
# A CPU build of torch (a bare `torch` requirement pulls a multi-GB CUDA build).
TORCH ?= torch==2.13.0
# Real sample scans beside the repository, where present: the demo also evaluates on them.
REAL_DATA ?= $(wildcard ../shared/data/real)

.PHONY: install test demo bench bench-step lint clean

install: $(STAMP)

$(STAMP): pyproject.toml Makefile pcal/nn/kernels.cpp
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing Debian's libusb-1.0-0 (Open3D needs it)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  else \
	    echo "pcal: Open3D needs Debian's libusb-1.0-0: run 'sudo apt-get install libusb-1.0-0', then 'make install'" >&2; \
	    exit 1; \
	  fi; }
	@command -v chromium >/dev/null || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing Debian's chromium (the labelling page's browser tests)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else \
	    echo "pcal: no chromium: the labelling page's browser tests will be skipped ('sudo apt-get install chromium' runs them)"; \
	  fi; }
	@command -v g++ >/dev/null || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing Debian's g++ (pcal's compiled sparse-convolution kernel)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq g++ >/dev/null; \
	  else \
	    echo "pcal: no g++: the sparse convolution will use its pure-torch path ('sudo apt-get install g++' builds the faster kernel)"; \
	  fi; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e '.[dev]'
	@if command -v g++ >/dev/null; then $(BIN)/python -m pcal.nn.kernels build; fi
	touch $(STAMP)

test: install
	$(BIN)/pytest

demo: install
	$(BIN)/pcal demo $(if $(REAL_DATA),--real-data $(REAL_DATA))

bench: install
	$(BIN)/python -m benchmarks.convert
	$(BIN)/python -m benchmarks.simulate
	$(BIN)/python -m benchmarks.sparse_conv
	$(BIN)/python -m benchmarks.select --pool 20
	$(BIN)/python -m benchmarks.active_round --scans 8 --rounds 3

# The training step against spconv (its CPU build, the optional `bench` extra), a few minutes.
bench-step: install
	$(BIN)/pip install -q -e '.[dev,bench]'
	$(BIN)/python -m benchmarks.minkunet_step

lint: install
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build pcal/nn/_build *.egg-info .pytest_cache .ruff_cache .hypothesis
