# `make test` and `make demo` do all set-up themselves on a fresh machine.
PYTHON ?= python3
TEST_VENV := .venv
DEMO_VENV := .venv-demo
DEMO_OUT ?= demo_out

.PHONY: test lint demo clean browser

# the test path pins the CPU build of torch (a range would pull a multi-GB CUDA build)
$(TEST_VENV)/.stamp: pyproject.toml
	test -x $(TEST_VENV)/bin/python || $(PYTHON) -m venv $(TEST_VENV)
	$(TEST_VENV)/bin/pip install -q --upgrade pip
	$(TEST_VENV)/bin/pip install -q "torch==2.13.0" -e ".[train,serve,dev,ray,openvino,fast]"
	touch $@

# the demo path installs the runtime dependencies only: no torch
$(DEMO_VENV)/.stamp: pyproject.toml
	test -x $(DEMO_VENV)/bin/python || $(PYTHON) -m venv $(DEMO_VENV)
	$(DEMO_VENV)/bin/pip install -q --upgrade pip
	$(DEMO_VENV)/bin/pip install -q -e .
	touch $@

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
	$(TEST_VENV)/bin/python -m pytest -q

demo: $(DEMO_VENV)/.stamp
	$(DEMO_VENV)/bin/superfusion demo --out $(DEMO_OUT)

clean:
	rm -rf $(TEST_VENV) $(DEMO_VENV) $(DEMO_OUT) .pytest_cache
