# Quickstart targets. `make demo` and `make test` install what they need first.
PYTHON ?= python3
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP := .setup.stamp

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml
	$(SUDO) apt-get update -qq
	$(SUDO) apt-get install -y -qq libusb-1.0-0 g++ >/dev/null
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PYTHON) -m pipelines.demo --out runs/demo

test: $(STAMP)
	$(PYTHON) -m pytest -q -x tests

clean:
	rm -rf runs $(STAMP)
