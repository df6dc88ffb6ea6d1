# The two commands: `make train` and `make test`. Both create .venv when it is missing.
VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
ARGS ?=
PYTEST_ARGS ?=
STAMP := $(VENV)/.relara-installed

.PHONY: train test test-slow lint install clean-venv render-deps

install: $(STAMP) render-deps

# With an NVIDIA GPU (nvidia-smi lists one) the CUDA build of jax comes too (the `cuda` extra).
EXTRAS := $(shell nvidia-smi -L >/dev/null 2>&1 && echo dev,cuda || echo dev)
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@case "$(EXTRAS)" in *cuda*) echo "nvidia-smi sees a GPU: installing the CUDA build of jax (the cuda extra)";; esac
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	@touch $(STAMP)

# env=ant_far unless ARGS names a task (env=) or a run to resume (resume=).
TRAIN_TASK := $(if $(filter env=% resume=%,$(ARGS)),,env=ant_far)
train: $(STAMP)
	$(PY) -m relara_jax.train $(TRAIN_TASK) $(ARGS)

# Two workers, one test file (or one group of files, tests/conftest.py's GROUPS) each at a time:
# the files of a group share their compiled functions.
PYTEST_WORKERS ?= 2
test: $(STAMP) render-deps
	$(PY) -m pytest -n $(PYTEST_WORKERS) --dist loadgroup $(PYTEST_ARGS)

test-slow: $(STAMP) render-deps
	$(PY) -m pytest -m slow $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check relara_jax envs experiments tests

# Offscreen rendering (`evaluate render=true`, tests/test_render.py) uses MuJoCo's OSMesa backend on
# CPU and EGL on GPU (the driver brings its EGL vendor library; libegl1 is the dispatcher).
# Missing libraries are installed with apt-get where apt exists, and the command says which and
# why before it does; elsewhere (no apt, or no root and no sudo) this only reports, and it never
# fails the build. Nothing else is installed with apt.
RENDER_LIBS := libOSMesa.so:libosmesa6 libEGL.so.1:libegl1
render-deps:
	@missing=""; libs="$$( { ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null; } )"; \
	for pair in $(RENDER_LIBS); do \
	  echo "$$libs" | grep -q "$${pair%%:*}" || missing="$$missing $${pair##*:}"; \
	done; \
	if [ -z "$$missing" ]; then :; \
	elif command -v apt-get >/dev/null 2>&1; then \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo "sudo -n" ); \
	  echo "make: installing$$missing with apt-get: MuJoCo's offscreen rendering needs them (evaluate render=true, tests/test_render.py)"; \
	  { $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; } \
	    || echo "warning: could not install$$missing; rendering (tests/test_render.py) may fail"; \
	else echo "make: note: missing$$missing and no apt-get here: install them for offscreen rendering (evaluate render=true, tests/test_render.py)"; fi

clean-venv:
	rm -rf $(VENV)
