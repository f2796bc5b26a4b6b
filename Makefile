# Two commands do all the set-up on a fresh clone: `make serve` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
ARGS ?=
PYTEST_ARGS ?=
# make test spreads the test files over worker processes (pytest-xdist); a file's tests stay
# together, so its module fixtures (a server, a browser) are made once. One worker more than the
# cores: the tests wait for servers, browsers and real-time animations part of the time, and on
# 2 cores 3 workers took 4:51 where 2 took 5:44 and 4 took 6:13 (docs/testing.md). WORKERS=0: one process.
WORKERS ?= $(shell $(PYTHON) -c 'import os; print(len(os.sched_getaffinity(0)) + 1)')
# Files go to the workers longest first (tests/file_seconds.json; `make test-durations` measures it).
PYTEST := $(BIN)/python -m pytest -n $(WORKERS) --dist loadfile --no-loadscope-reorder
N ?= 5

.PHONY: serve test test-slow test-durations test-repeat test-busy screenshot demo clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch is pinned first: this machine holds a CPU build of 2.13.0, an unpinned torch pulls CUDA.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e .
	touch $@

# The cluster extra (Ray) too, so the Ray rollout test runs on a fresh clone.
$(VENV)/.installed-test: $(VENV)/.installed
	$(BIN)/pip install -q -e ".[test,cluster]"
	touch $@

# Debian's chromium for the browser tests (Playwright's own browser download is unreachable here).
/usr/bin/chromium:
	@if [ "$$(id -u)" = 0 ]; then \
		(apt-get update -q && apt-get install -y -q chromium) >/dev/null || echo "warning: could not install chromium; browser tests will be skipped"; \
	else echo "warning: not root, cannot apt-get install chromium; browser tests will be skipped"; fi

serve: $(VENV)/.installed
	$(BIN)/jenga-viz serve $(ARGS)

test: $(VENV)/.installed-test /usr/bin/chromium
	$(PYTEST) $(PYTEST_ARGS)

# The "alone" tests check what a lowest-priority process does, so they run after the rest, one at a
# time: beside the other slow tests such a process gets no CPU for minutes. (Exit 5: none selected.)
test-slow: $(VENV)/.installed-test /usr/bin/chromium
	@status=0; \
	$(PYTEST) -m "slow and not alone" $(PYTEST_ARGS) || [ $$? -eq 5 ] || status=1; \
	$(BIN)/python -m pytest -m "slow and alone" $(PYTEST_ARGS) || [ $$? -eq 5 ] || status=1; \
	exit $$status

# The default suite, writing the seconds each test file took to tests/file_seconds.json (commit it:
# make test hands out the longest files first).
test-durations: $(VENV)/.installed-test /usr/bin/chromium
	$(PYTEST) --record-file-seconds tests/file_seconds.json $(PYTEST_ARGS)

# The default suite N times in a row (make test-repeat N=5): a pass count, and exit 1 if any run failed.
test-repeat: $(VENV)/.installed-test /usr/bin/chromium
	@passed=0; \
	for i in $$(seq 1 $(N)); do \
		echo "== test-repeat: run $$i of $(N)"; \
		if $(PYTEST) $(PYTEST_ARGS); then passed=$$((passed + 1)); fi; \
	done; \
	echo "$$passed/$(N) runs passed"; \
	test $$passed -eq $(N)

# test-repeat with both cores kept busy by two CPU-bound processes (make test-busy N=3): the
# suite must not need idle cores. The burners are stopped however the runs end.
test-busy: $(VENV)/.installed-test /usr/bin/chromium
	@$(BIN)/python scripts/cpu_burners.py --count 2 -- $(MAKE) --no-print-directory test-repeat N=$(N) PYTEST_ARGS="$(PYTEST_ARGS)"

# Rewrite docs/screenshot.png (the README's) and docs/q-overlay.png from the browser tests.
screenshot: $(VENV)/.installed-test /usr/bin/chromium
	JENGA_VIZ_UPDATE_SCREENSHOT=1 $(BIN)/python -m pytest tests/test_browser.py -k "play_a_game or the_q_overlay" $(PYTEST_ARGS)

# Rewrite docs/demo.gif (the README's animated picture): a real `jenga-viz serve` and chromium,
# the agent playing a pybullet game with the Q-values overlay on (make demo ARGS="--moves 10").
demo: $(VENV)/.installed-test /usr/bin/chromium
	$(BIN)/python scripts/demo.py --out docs/demo.gif $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
