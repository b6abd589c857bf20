# Quickstart targets. `make demo` and `make test` install what they need first.
PYTHON ?= python3
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP := .setup.stamp

.PHONY: setup demo test test-fast lint docs bench clean

$(STAMP): pyproject.toml
	$(SUDO) apt-get update -qq
	$(SUDO) apt-get install -y -qq libusb-1.0-0 g++ chromium >/dev/null
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e '.[test,docs]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PYTHON) -m pipelines.demo --out runs/demo

# Only the pytest plugins the suite uses. Auto-loaded plugins (dash's, which open3d brings)
# have every module of their package assertion-rewritten on import, about 5 s a run.
PYTEST := PYTEST_DISABLE_PLUGIN_AUTOLOAD=1 $(PYTHON) -m pytest -p _hypothesis_pytestplugin

# two pytest-xdist workers of one thread each: 2 cores run the suite in about 4 minutes
test: lint docs
	OMP_NUM_THREADS=1 $(PYTEST) -p xdist.plugin -n 2 --dist worksteal -q -x tests

# the edit-test loop: everything but the tests that train a model or run a pipeline, on two
# pytest-xdist workers of one thread each (1.4x one worker of two threads on 2 cores), without
# the plugin that reports exceptions raised in finalizers: its forced garbage collections,
# with torch loaded, cost 3-5 s of a 55-60 s run (`make test`, which CI runs, keeps it)
test-fast: lint
	OMP_NUM_THREADS=1 $(PYTEST) -p xdist.plugin -p no:unraisableexception -n 2 --dist worksteal -q -x -m "not slow" tests

lint: $(STAMP)
	$(PYTHON) -m ruff check .
	$(PYTHON) -m ruff format --check .

# the documentation site (site/index.html); --strict: a broken link, a missing page or a failing
# docstring reference fails the build, and so `make test`
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(PYTHON) -m mkdocs build --strict -q

clean:
	rm -rf runs site $(STAMP)
