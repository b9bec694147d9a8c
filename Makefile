# `make test` and `make demo` do all set-up themselves on a fresh machine.
PYTHON ?= python3
TEST_VENV := .venv
DEMO_VENV := .venv-demo
DEMO_OUT ?= demo_out
# extra pytest arguments, e.g. make test PYTEST_ARGS="-k service -x"
PYTEST_ARGS ?=
# test processes (pytest-xdist), one per core by default; whole files go to one process, so
# a file's module fixtures are built once; PYTEST_WORKERS=0 runs the suite in this process
PYTEST_WORKERS ?= auto
# every install takes its exact versions from the lock file (`make lock` refreshes it);
# --build-constraint holds the build backend (setuptools) to it too
LOCK := constraints.txt
PIP_LOCKED = pip install -q -c $(LOCK) --build-constraint $(LOCK)

.PHONY: test lint demo clean browser lock

# the test path pins the CPU build of torch (a range would pull a multi-GB CUDA build)
$(TEST_VENV)/.stamp: pyproject.toml $(LOCK)
	test -x $(TEST_VENV)/bin/python || $(PYTHON) -m venv $(TEST_VENV)
	$(TEST_VENV)/bin/pip install -q -c $(LOCK) pip
	$(TEST_VENV)/bin/$(PIP_LOCKED) "torch==2.13.0" -e ".[train,serve,dev,ray,openvino,fast,imagenet]"
	touch $@

# the demo path: the runtime and the service (serve, view), no torch
$(DEMO_VENV)/.stamp: pyproject.toml $(LOCK)
	test -x $(DEMO_VENV)/bin/python || $(PYTHON) -m venv $(DEMO_VENV)
	$(DEMO_VENV)/bin/pip install -q -c $(LOCK) pip
	$(DEMO_VENV)/bin/$(PIP_LOCKED) -e ".[serve]"
	touch $@

# re-resolve every dependency afresh and rewrite the lock file (then: make clean test)
lock:
	scripts/lock.sh $(PYTHON)

# static checks first: ruff (style, imports, unused names) and pyright (types; the
# package resolves through tools/static, see pyproject.toml); both must be clean
lint: $(TEST_VENV)/.stamp
	$(TEST_VENV)/bin/ruff check .
	$(TEST_VENV)/bin/pyright

# the viewer's test drives a headless Chromium (Debian's package; Playwright's own browser
# download is not used)
browser:
	@command -v chromium >/dev/null || command -v chromium-browser >/dev/null || \
	  (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium) || \
	  (echo "make test: the viewer test needs Chromium: apt-get install chromium" >&2; false)

test: lint browser
	$(TEST_VENV)/bin/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

demo: $(DEMO_VENV)/.stamp
	$(DEMO_VENV)/bin/superfusion demo --out $(DEMO_OUT)

clean:
	rm -rf $(TEST_VENV) $(DEMO_VENV) $(DEMO_OUT) .pytest_cache
