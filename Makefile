# Set-up and entry points. `make demo` and `make test` create .venv with Python 3.12 when absent.
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# Python 3.12: PYTHON=... overrides; else python3.12 on PATH (if it really runs); else a pyenv 3.12.
PYTHON ?= $(shell for p in python3.12 $$(pyenv root 2>/dev/null)/versions/3.12*/bin/python $$HOME/.pyenv/versions/3.12*/bin/python; do \
	if "$$p" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' >/dev/null 2>&1; then echo "$$p"; break; fi; done)

export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: demo test test-slow lint format install

$(VPY):
	@if [ -z "$(PYTHON)" ]; then \
		echo "error: no Python 3.12 found. Install it (e.g. 'pyenv install 3.12') or run 'make PYTHON=/path/to/python3.12 ...'." >&2; \
		exit 1; fi
	"$(PYTHON)" -m venv $(VENV)
	$(VPY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(VPY)
	$(VPY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/egox-demo --root outputs/demo

test: $(STAMP)
	$(VPY) -m pytest -q -n 2 --dist loadgroup

test-slow: $(STAMP)
	$(VPY) -m pytest -q -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format . && $(VENV)/bin/ruff check --fix .
