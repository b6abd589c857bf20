# Quickstart targets. `make demo` and `make test` install what they need first.
PYTHON ?= python3
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP := .setup.stamp

.PHONY: setup demo test test-fast lint bench clean

$(STAMP): pyproject.toml
	$(SUDO) apt-get update -qq
	$(SUDO) apt-get install -y -qq libusb-1.0-0 g++ >/dev/null
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PYTHON) -m pipelines.demo --out runs/demo

test: lint
	$(PYTHON) -m pytest -q -x tests

# the edit-test loop: everything but the tests that train a model or run a pipeline
test-fast: lint
	$(PYTHON) -m pytest -q -x -m "not slow" tests

lint: $(STAMP)
	$(PYTHON) -m ruff check .
	$(PYTHON) -m ruff format --check .

clean:
	rm -rf runs $(STAMP)
