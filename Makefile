# Two commands set up a fresh machine: `make demo` and `make test`. Both go through `make install`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
APT_PKGS := libusb-1.0-0 libgomp1
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
PYTEST_ARGS ?= -n 2

.PHONY: install system-deps demo test test-fast test-slow lint format clean

install: $(STAMP)

system-deps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $$missing; \
	fi

$(VENV)/bin/python:
	python3.11 -m venv $(VENV) 2>/dev/null || python3 -m venv $(VENV)

$(STAMP): pyproject.toml | $(VENV)/bin/python
	$(MAKE) system-deps
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned: pip takes the CPU build from local disk, never a CUDA download
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: install
	$(VENV)/bin/gpc demo

test: install lint
	$(PY) -m pytest $(PYTEST_ARGS) -m "not slow"
	$(PY) -m pytest $(PYTEST_ARGS) -m slow

test-fast: install
	$(PY) -m pytest $(PYTEST_ARGS) -m "not slow"

test-slow: install
	$(PY) -m pytest $(PYTEST_ARGS) -m slow

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

format: install
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
