# Two entry points for a fresh machine: `make demo` (main job) and `make test` (all checks).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH_INDEX ?=
# test processes (pytest-xdist), one per core of a 2-core machine; each computes on one thread
TEST_WORKERS ?= 2

.PHONY: demo test test-slow lint format bench clean system-deps

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned, so that no dependency pulls another build; TORCH_INDEX picks
	# where from (e.g. make TORCH_INDEX=https://download.pytorch.org/whl/cpu for the CPU build)
	$(BIN)/pip install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

DEMO_RUN := runs/quick-$(shell date +%Y%m%d-%H%M%S)

demo: $(STAMP)
	@echo "make demo: LEGION learns reach, drawer-close and handle-press one after another;"
	@echo "about half an hour on a 2-core CPU (longer on a slower one), then an HTML report."
	$(BIN)/legion check-env reach --episodes 3
	$(BIN)/legion train --preset quick --out $(DEMO_RUN)
	$(BIN)/legion report $(DEMO_RUN) --out $(DEMO_RUN)/report --no-progress
	@echo "the report of this run: $(DEMO_RUN)/report/report.html"

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

# chromium and libosmesa6 for the report-rendering and compose-video tests (apt-get, when
# root or password-less sudo; otherwise those tests skip and say why)
system-deps:
	.ci/system-deps

test: $(STAMP) lint system-deps
	$(BIN)/pytest -q -m "not slow" -n $(TEST_WORKERS) --dist loadfile --durations=20

test-slow: $(STAMP)
	$(BIN)/pytest -q -m slow

format: $(STAMP)
	$(BIN)/ruff format src tests benchmarks
	$(BIN)/ruff check --fix src tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/env_throughput.py
	$(BIN)/python benchmarks/learner_throughput.py

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info
