# Two commands on a fresh machine: `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
DEMO_OUT ?= demo_out
LINTED := src tests benchmarks tools

.PHONY: install lint test test-fast demo clean

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# CPU wheel first (served from local disk here); a bare `torch` would pull a multi-GB CUDA build.
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[cnn,distributed,serve,interchange,test]'
	touch $@

install: $(VENV)/.installed

lint: install
	$(VENV)/bin/ruff check $(LINTED)
	$(VENV)/bin/ruff format --check $(LINTED)

test: install
	$(PY) -m pytest -q tests

# the quick loop: everything but the end-to-end runs marked slow
test-fast: install
	$(PY) -m pytest -q -m "not slow" tests

demo: install
	$(VENV)/bin/inloc demo --out $(DEMO_OUT)

clean:
	rm -rf $(VENV) $(DEMO_OUT) build src/*.egg-info
