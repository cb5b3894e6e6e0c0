# Two commands do all the set-up on a fresh machine with Python 3.11 and the package registries:
#   make demo   - virtual environment, pinned dependencies, a synthetic scene mapped to out/demo
#   make test   - the same environment, then the whole test suite
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# DDS stays on this machine: every process started from here that may start rclpy
# discovers only on localhost, in a random domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c 'import random; print(random.randint(1, 100))')
export AMENT_PREFIX_PATH := $(abspath $(VENV))
unexport _ROS_WHEELS_BOOTSTRAP_COMPLETE

.PHONY: demo test venv clean bench

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt 2>$(VENV)/pip.log \
		|| { cat $(VENV)/pip.log; exit 1; }
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e . 2>$(VENV)/pip.log \
		|| { cat $(VENV)/pip.log; exit 1; }
	$(PY) -c "import torch, rclpy, skimage, trimesh, rosbags, jointfusion_ros"
	test -x $(VENV)/bin/jointfusion
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/jointfusion demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider test

bench: $(STAMP)
	$(VENV)/bin/jointfusion bench integrate

clean:
	rm -rf $(VENV) out build install log
