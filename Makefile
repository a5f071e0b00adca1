# Everything a fresh machine needs: `make test` and `make quickstart` set up .venv themselves.
PYTHON ?= $(shell (pyenv root 2>/dev/null || echo $$HOME/.pyenv))/versions/3.12.1/bin/python
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test quickstart venv clean system-deps

venv: $(STAMP)

# Headless rendering (MuJoCo through EGL, Mesa's software driver on CPU machines).
system-deps:
	@if ! ldconfig -p | grep -q libEGL_mesa; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && apt-get install -y -qq libegl1 libopengl0 libegl-mesa0 libgl1-mesa-dri; \
	  else echo "install libegl1 libopengl0 libegl-mesa0 libgl1-mesa-dri for headless rendering"; exit 1; fi; \
	fi

# Install without pip's one-core byte-compile of every file (half the install, mostly unused
# TensorFlow), then import what the entrypoints and tests load, two processes at once, to write
# only those .pyc files (and check the install; one launch module, as each defines its flags).
# WRITE_PYC unsets PYTHONDONTWRITEBYTECODE: without .pyc files every process recompiles its imports.
WARM_IMPORTS := launch.reproduce, launch.common, ptr_jax.train, ptr_jax.evaluation, ptr_jax.data, \
  ptr_jax.device_data, envs.vector_env, envs.suites, mujoco.mjx, tensorflow_datasets, \
  matplotlib.pyplot, scipy.stats, tensorboardX, pytest, xdist
WRITE_PYC := env -u PYTHONDONTWRITEBYTECODE MUJOCO_GL=egl JAX_PLATFORMS=cpu
$(STAMP): setup.cfg constraints.txt pyproject.toml | system-deps
	@test -x "$(PYTHON)" || (echo "Python 3.12 not found at $(PYTHON); set PYTHON=/path/to/python3.12" && exit 1)
	$(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q --no-compile -c constraints.txt -e ".[tf,test]"
	$(WRITE_PYC) $(VPY) -c "import tensorflow" & \
	  $(WRITE_PYC) $(VPY) -c "import $(WARM_IMPORTS)" && wait $$!
	touch $(STAMP)

# Two pytest workers (pytest-xdist): XLA's CPU compiles are single-threaded, so two processes
# keep both cores busy; TEST_WORKERS=0 runs the suite in one process.
TEST_WORKERS ?= 2

test: $(STAMP) system-deps
	$(WRITE_PYC) $(VPY) -m pytest -n $(TEST_WORKERS) --dist worksteal

quickstart: $(STAMP) system-deps
	$(WRITE_PYC) $(VPY) -m launch.quickstart --workdir=runs/quickstart

clean:
	rm -rf $(VENV) build *.egg-info
