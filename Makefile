# Everything a fresh machine with only Python 3.11 needs: `make demo`, `make test`, `make bench`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
# The runtime dependencies only (demo, bench, figures), and those with the test extras (test).
RUNTIME := $(VENV)/.installed-runtime
STAMP   := $(VENV)/.installed

.PHONY: demo test test-slow test-all bench figures clean

$(RUNTIME): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(RUNTIME)

$(STAMP): $(RUNTIME)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(RUNTIME)
	$(BIN)/mavroute demo

# The default run leaves out the tests marked slow (whole-system runs of tens of seconds);
# `make test-slow` runs only those, `make test-all` both. CI runs both. `make test` runs on
# TEST_JOBS pytest-xdist workers (most of its time is tests waiting on sockets and real
# `mavroute serve` subprocesses); TEST_JOBS=0 runs it in this process, one test at a time.
TEST_JOBS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" -n $(TEST_JOBS) --dist worksteal

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

# Options after BENCH_ARGS, e.g. make bench BENCH_ARGS="--only ingest" or BENCH_ARGS=--quick.
bench: $(RUNTIME)
	$(BIN)/python -m tools.bench $(BENCH_ARGS)

# Every experiment's CSV and PNG from nothing (out/figures/), then the tables of
# docs/RESULTS-experiments.md and docs/figures/*.png from them. delay-nodes routes 200 flows
# per N with both presets (--seeds 10 x 20 flows); its paper-parameter half is most of the
# wall time. FIGURES_ARGS=--workers 2 runs the sweeps on a Dask LocalCluster instead of the
# local process pool.
FIGURES_OUT  := out/figures
FIGURES_ARGS ?= --jobs 2
EXP          := $(BIN)/mavroute experiment
figures: $(RUNTIME)
	rm -rf $(FIGURES_OUT)
	$(EXP) robustness      --seeds 20 $(FIGURES_ARGS) --out $(FIGURES_OUT)/robustness
	$(EXP) reward-episodes --seeds 20 $(FIGURES_ARGS) --out $(FIGURES_OUT)/reward-episodes
	$(EXP) steps-episodes  --seeds 20 $(FIGURES_ARGS) --out $(FIGURES_OUT)/steps-episodes
	$(EXP) hops            --seeds 10 $(FIGURES_ARGS) --out $(FIGURES_OUT)/hops
	$(EXP) delay-nodes     --seeds 10 $(FIGURES_ARGS) --out $(FIGURES_OUT)/delay-nodes
	$(EXP) reward-episodes --seeds 20 $(FIGURES_ARGS) --attack relays \
	    --out $(FIGURES_OUT)/variants/relays/reward-episodes
	$(EXP) delay-nodes     --seeds 10 $(FIGURES_ARGS) --attack relays --preset default \
	    --out $(FIGURES_OUT)/variants/relays/delay-nodes
	$(EXP) reward-episodes --seeds 20 $(FIGURES_ARGS) --reward paper \
	    --out $(FIGURES_OUT)/variants/paper-reward/reward-episodes
	$(EXP) reward-episodes --seeds 20 $(FIGURES_ARGS) --preset paper --epsilon 0.1 \
	    --out $(FIGURES_OUT)/variants/eps-0.1/reward-episodes
	$(EXP) reward-episodes --seeds 20 $(FIGURES_ARGS) --preset paper --epsilon 0.3 \
	    --out $(FIGURES_OUT)/variants/eps-0.3/reward-episodes
	$(EXP) delay-nodes     --seeds 5 $(FIGURES_ARGS) --preset default --flows 4 \
	    --nodes 20,50,100,200,500,1000 --density constant \
	    --out $(FIGURES_OUT)/variants/density/delay-nodes
	$(EXP) delay-nodes     --seeds 5 $(FIGURES_ARGS) --preset default --flows 4 \
	    --nodes 20,50,100,200,500,1000 --queues grow \
	    --out $(FIGURES_OUT)/variants/queues/delay-nodes
	$(EXP) delay-nodes     --seeds 5 $(FIGURES_ARGS) --preset default --flows 4 \
	    --nodes 20,50,100,200,500,1000 --budget 10 \
	    --out $(FIGURES_OUT)/variants/budget/delay-nodes
	$(EXP) delay-nodes     --seeds 10 $(FIGURES_ARGS) --preset default --t-max-us 150 \
	    --out $(FIGURES_OUT)/variants/tmax/delay-nodes
	$(EXP) hops            --seeds 10 $(FIGURES_ARGS) --preset default --gamma 0.9 \
	    --out $(FIGURES_OUT)/variants/gamma-0.9/hops
	$(EXP) reward-episodes --seeds 20 $(FIGURES_ARGS) --traces replacing \
	    --out $(FIGURES_OUT)/variants/traces/reward-episodes
	$(EXP) hops            --seeds 10 $(FIGURES_ARGS) --traces replacing \
	    --out $(FIGURES_OUT)/variants/traces/hops
	$(EXP) field           --full $(FIGURES_ARGS) --out $(FIGURES_OUT)/field
	$(BIN)/python -m mavroute.experiments.report $(FIGURES_OUT) --write docs/RESULTS-experiments.md
	$(BIN)/python -m mavroute.experiments.report $(FIGURES_OUT) --only field --write docs/FIELD.md

clean:
	rm -rf $(VENV) build *.egg-info
