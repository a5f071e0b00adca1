# Everything a fresh machine needs: `make test` and `make quickstart` set up .venv themselves.
PYTHON ?= $(shell (pyenv root 2>/dev/null || echo $$HOME/.pyenv))/versions/3.12.1/bin/python
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test quickstart venv clean

venv: $(STAMP)

$(STAMP): setup.cfg constraints.txt pyproject.toml
	@test -x "$(PYTHON)" || (echo "Python 3.12 not found at $(PYTHON); set PYTHON=/path/to/python3.12" && exit 1)
	$(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -c constraints.txt -e ".[tf,test]"
	touch $(STAMP)

test: $(STAMP)
	JAX_PLATFORMS=cpu $(VPY) -m pytest

quickstart: $(STAMP)
	JAX_PLATFORMS=cpu $(VPY) -m launch.quickstart --workdir=runs/quickstart

clean:
	rm -rf $(VENV) build *.egg-info
