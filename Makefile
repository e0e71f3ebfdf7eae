# Lacero developer entry points.
#
#   make setup   create/update .venv/ (all three packages + dev tools, pinned by uv.lock)
#   make demo    start a server and replay a gesture against it (lacero-sim demo)
#   make test    run the test suite
#   make bench   run the benchmarks (bench/run_all.py)
#
# Needs only python3 (3.11+), git and make. uv itself is pip-installed into a
# private bootstrap venv under .cache/ at a pinned version; uv then installs
# everything else from uv.lock. uv is never allowed to download a Python build:
# it uses the python3 found on PATH.

PYTHON      ?= python3
UV_VERSION  := 0.13.14

BOOTSTRAP   := .cache/bootstrap
UV          := $(BOOTSTRAP)/bin/uv
UV_STAMP    := $(BOOTSTRAP)/.uv-$(UV_VERSION).stamp
VENV        := .venv
SETUP_STAMP := $(VENV)/.lacero-setup.stamp
PYPROJECTS  := pyproject.toml protocol/pyproject.toml server/pyproject.toml client-sim/pyproject.toml

# uv: never fetch a Python build; always use the repo's .venv.
export UV_PYTHON_DOWNLOADS := never
export UV_PROJECT_ENVIRONMENT := $(CURDIR)/$(VENV)

.DEFAULT_GOAL := setup
.PHONY: setup demo test bench lock clean

setup: $(SETUP_STAMP)

# Private pip-installed uv. Re-done only when UV_VERSION changes.
$(UV_STAMP):
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null || { \
	  echo "error: '$(PYTHON)' must be Python 3.11 or newer (found: $$($(PYTHON) --version 2>&1))." >&2; \
	  exit 1; }
	@rm -rf $(BOOTSTRAP) && mkdir -p $(dir $(BOOTSTRAP))
	@echo "==> creating bootstrap venv $(BOOTSTRAP) with $$($(PYTHON) --version 2>&1)"
	@$(PYTHON) -m venv $(BOOTSTRAP) >$(BOOTSTRAP).log 2>&1 || { \
	  cat $(BOOTSTRAP).log >&2; rm -rf $(BOOTSTRAP) $(BOOTSTRAP).log; \
	  echo "" >&2; \
	  echo "error: '$(PYTHON) -m venv' failed (ensurepip is probably missing)." >&2; \
	  echo "       On Debian/Ubuntu run:  apt-get install python3-venv   and retry 'make setup'." >&2; \
	  exit 1; }
	@rm -f $(BOOTSTRAP).log
	@echo "==> installing uv==$(UV_VERSION) into $(BOOTSTRAP)"
	@$(BOOTSTRAP)/bin/python -m pip install --quiet --disable-pip-version-check uv==$(UV_VERSION)
	@touch $@

# The project venv. Re-synced only when the lock or a pyproject changes
# (or .venv/ was deleted); otherwise `make setup` is a no-op.
# --compile-bytecode writes every installed module's .pyc now: a process start then reads bytecode instead
# of compiling numba's, trimesh's and numpy's sources (about 1 s of the server's start where
# PYTHONDONTWRITEBYTECODE is set, as on CI runners, so Python never caches them itself).
$(SETUP_STAMP): $(UV_STAMP) uv.lock $(PYPROJECTS) Makefile
	@echo "==> uv sync --frozen --compile-bytecode into $(VENV)/"
	@$(UV) sync --frozen --compile-bytecode --python $(PYTHON)
	@test -x $(VENV)/bin/lacero-server && test -x $(VENV)/bin/lacero-sim || { \
	  echo "error: console scripts missing from $(VENV)/bin after sync" >&2; exit 1; }
	@touch $@

demo: setup
	$(VENV)/bin/lacero-sim demo

test: setup
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

bench: setup
	@if [ -f bench/run_all.py ]; then \
	  $(VENV)/bin/python bench/run_all.py; \
	else \
	  echo "bench: bench/run_all.py does not exist yet; nothing to run."; \
	fi

# Re-resolve uv.lock after editing dependencies in any pyproject.toml
# (needs PyPI). Commit the updated uv.lock.
lock: $(UV_STAMP)
	$(UV) lock --python $(PYTHON)

clean:
	rm -rf $(VENV) .cache .pytest_cache
