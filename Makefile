# lidar_sweep: set-up, build, demo, tests and benchmarks on Debian 12 (run as root on a fresh machine).
# Each target installs what it is missing and is quick when nothing is.
SHELL := /bin/bash
ROOT := $(CURDIR)
VENV := $(ROOT)/.venv
WS := $(ROOT)/.ws
PY := $(VENV)/bin/python3
DEMO_DIR ?= $(ROOT)/demo_out

APT_PACKAGES := $(shell grep -v '^\#' $(ROOT)/apt-packages.txt)

# Every command that needs ROS runs in the workspace's environment with the venv's python first on PATH
# (the python3 first on PATH here may be one that cannot see Debian's ROS packages).
ROSENV := source $(WS)/devel/setup.bash && export PATH=$(VENV)/bin:$$PATH &&

.PHONY: all setup apt venv build demo test test-noetic lint bench clean
all: build

setup: apt venv build

apt:
	@missing=$$(dpkg-query -W -f='$${Package} $${Status}\n' $(APT_PACKAGES) 2>/dev/null \
	    | awk '$$NF=="installed"{print $$1}' | sort | comm -13 - <(tr ' ' '\n' <<<"$(APT_PACKAGES)" | grep . | sort)); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:" $$missing; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	fi

venv: apt $(VENV)/.installed
$(VENV)/.installed: requirements-venv.txt
	@[ -x $(PY) ] || /usr/bin/python3 -m venv --system-site-packages $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements-venv.txt
	@touch $@

build: venv
	@# The workspace's package folder links each top-level entry of the repository, not the repository itself:
	@# a link to the root would make the tree contain itself (.ws inside it), which rosrun's find trips over.
	@[ ! -L $(WS)/src/lidar_sweep ] || rm $(WS)/src/lidar_sweep
	@mkdir -p $(WS)/src/lidar_sweep && for f in $(ROOT)/*; do ln -sfn $$f $(WS)/src/lidar_sweep/; done
	@cd $(WS) && \
	  catkin_make -DPYTHON_EXECUTABLE=$(PY) -DCATKIN_ENABLE_TESTING=OFF > $(WS)/build.log 2>&1 \
	  || { tail -40 $(WS)/build.log; echo "catkin_make failed: see $(WS)/build.log"; exit 1; }
	@echo "built: source $(WS)/devel/setup.bash"

demo: build
	$(ROSENV) $(PY) -m lidar_sweep.tools.demo --out $(DEMO_DIR)

lint: venv
	$(VENV)/bin/vermin --target=3.8- --no-tips --violations --eval-annotations src scripts bench
	$(VENV)/bin/ruff check --target-version py38 src scripts test bench

# -n auto --dist loadfile (pytest-xdist): one worker per core, each with its own roscore (test/conftest.py) and
# every file on one worker; the live tests mostly wait on real time, so two cores halve the run.
test: build lint test-noetic
	$(ROSENV) $(PY) -m pytest -q -n auto --dist loadfile test

# The Noetic floor, run: the ROS-free core's unit tests (test/core_tests.txt) under Python 3.8 with Ubuntu
# 20.04's NumPy 1.17.4 (test/requirements-noetic.txt, from PyPI) in a venv of their own, .venv38/ (made once).
# Where no Python 3.8 is here (pyenv's, or python3.8 on PATH), it says so and skips.
VENV38 := $(ROOT)/.venv38
NOETIC_REQUIREMENTS := $(ROOT)/test/requirements-noetic.txt
CORE_TESTS := $(shell grep -v '^\#' $(ROOT)/test/core_tests.txt)
test-noetic:
	@py38=; for candidate in $$(ls -d $$(pyenv root 2>/dev/null)/versions/3.8*/bin/python3.8 2>/dev/null) \
	    $$(command -v python3.8); do \
	  if "$$candidate" -c 'import sys; assert sys.version_info[:2] == (3, 8)' 2>/dev/null; then py38=$$candidate; fi; \
	done; \
	if [ -z "$$py38" ]; then \
	  echo "test-noetic: no Python 3.8 interpreter on this machine: SKIPPED the core's tests under Python 3.8 / NumPy 1.17"; \
	  exit 0; \
	fi; \
	if [ ! $(VENV38)/.installed -nt $(NOETIC_REQUIREMENTS) ]; then \
	  echo "test-noetic: making $(VENV38) from $$py38"; rm -rf $(VENV38); \
	  "$$py38" -m venv $(VENV38) \
	  && $(VENV38)/bin/pip install -q --disable-pip-version-check -r $(NOETIC_REQUIREMENTS) \
	  && touch $(VENV38)/.installed || { echo "test-noetic: could not make $(VENV38)"; exit 1; }; \
	fi; \
	echo "test-noetic: the core's unit tests under $$($(VENV38)/bin/python -c 'import sys, numpy; \
	  print("Python %d.%d.%d, NumPy %s" % (sys.version_info[:3] + (numpy.__version__,)))')"; \
	cd $(ROOT) && PYTHONPATH=$(ROOT)/src $(VENV38)/bin/python -m pytest -q -p no:cacheprovider $(CORE_TESTS)

bench: build
	@set -e; for b in bench/bench_*.py; do echo "== $$b"; $(ROSENV) $(PY) $$b; done

clean:
	rm -rf $(WS) $(DEMO_DIR) .pytest_cache $(VENV38)
