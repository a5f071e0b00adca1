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

# pip byte-compiles the installed files (TensorFlow's thousands) on one core: half of the install.
# compileall does it on every core instead. (It must be done: these machines set
# PYTHONDONTWRITEBYTECODE, so without .pyc files every process compiles what it imports, 44 s
# instead of 15 s for TF, jax, flax, orbax, mujoco and tfds.) Files that do not compile (test
# data in some packages) are left as they are. 2-core CPU machine, 2026-12-20: 184 s -> 87 +
# 72 s (NOTES.md, session 23).
$(STAMP): setup.cfg constraints.txt pyproject.toml | system-deps
	@test -x "$(PYTHON)" || (echo "Python 3.12 not found at $(PYTHON); set PYTHON=/path/to/python3.12" && exit 1)
	$(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q --no-compile -c constraints.txt -e ".[tf,test]"
	-$(VPY) -m compileall -qq -j 0 $(VENV)/lib
	touch $(STAMP)

# Two pytest workers (pytest-xdist): XLA's CPU compiles are single-threaded, so two processes
# keep both cores busy; TEST_WORKERS=0 runs the suite in one process.
TEST_WORKERS ?= 2

test: $(STAMP) system-deps
	MUJOCO_GL=egl JAX_PLATFORMS=cpu $(VPY) -m pytest -n $(TEST_WORKERS) --dist worksteal

quickstart: $(STAMP) system-deps
	MUJOCO_GL=egl JAX_PLATFORMS=cpu $(VPY) -m launch.quickstart --workdir=runs/quickstart

clean:
	rm -rf $(VENV) build *.egg-info
