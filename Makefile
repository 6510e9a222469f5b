# tljax: every target bootstraps its own virtualenv in .venv on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
STAMP_EXP := $(VENV)/.installed-experiments
STAMP_BENCH := $(VENV)/.installed-bench

.PHONY: test test-slow test-all pretrain sweep online bench lint browser-deps experiments experiments-automata experiments-online clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $@

$(STAMP_EXP): $(STAMP)
	$(PY) -m pip install -q -e ".[dev,experiments]"
	touch $@

$(STAMP_BENCH): $(STAMP_EXP)
	$(PY) -m pip install -q -e ".[dev,experiments,bench]"
	touch $@

# Most of the suite's time is XLA compiling, which keeps about one core busy: two workers
# (pytest-xdist), each taking whole files, so that a module's fixtures are built once.
# --durations: the slowest tests in every log, to watch the default run.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

# The tests marked "slow", kept out of the default run: its longest end-to-end runs (exact
# resume of sweeps and runs, several devices and processes, kills mid-run, the early stop, ...).
# CI runs them after `make test`.
test-slow: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m slow --durations=15

# Both, as CI runs them (.ci/run).
test-all: test test-slow

pretrain: $(STAMP)
	$(PY) -m tljax pretrain $(ARGS)

# A hyperparameter sweep, all members in one compiled program (docs/sweeps.md); SPEC names the
# spec file, ARGS adds flags (--minutes, --total-iterations, --devices, --resume, ...).
SPEC ?= experiments/sweeps/letter_lr_seed.json
sweep: $(STAMP_EXP)
	$(PY) -m tljax sweep --spec $(SPEC) $(ARGS)

# The joint loop on Letter with the committed shield, the constraint "ab | cd" and the simulated
# oracle: 3000 episodes, about a minute on 2 cores. ARGS adds flags (see python -m tljax online -h).
online: $(STAMP)
	$(PY) -m tljax online --env Letter-7x7 --shield pretrained/letter-shield --constraint "ab | cd" \
		--method proposed --episodes 3000 --seed 0 --out runs/online $(ARGS)

# Headless Chromium, its driver and Graphviz (Debian packages; apt-get needs root) and selenium,
# for the labelling page's real-browser test (tests/test_web.py skips it without them) and
# experiments/labelling_page.py.
browser-deps: $(STAMP)
	command -v chromium >/dev/null && command -v chromedriver >/dev/null && command -v dot >/dev/null \
		|| (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver graphviz)
	$(PY) -m pip install -q -e ".[dev,browser]"

bench: $(STAMP_BENCH)
	for f in benchmarks/*.py; do $(PY) $$f || exit 1; done

lint: $(STAMP)
	$(PY) -m ruff check tljax tests experiments benchmarks

experiments-automata: $(STAMP_EXP)
	$(PY) experiments/automaton_learning.py $(ARGS)

# The paper's Figure 6 on Letter (4 constraints x 2 seeds x 4 methods, about 35 min on 2 cores);
# ARGS="--env Maze-11x11 --seeds 0" for the Maze half (about 80 min).
experiments-online: $(STAMP_EXP)
	$(PY) experiments/online.py --env Letter-7x7 --seeds 0 1 $(ARGS)

experiments: experiments-automata experiments-online

clean:
	rm -rf $(VENV) build *.egg-info
