# bcsac: `make demo` runs the whole pipeline on the built-in synthetic sample (a simulated policy
# table, $(DEMO)/scene.png, difficulty labels / model / scores, the bucket table with
# $(DEMO)/ds/plots/buckets.png, the log tracker, a BC training on perturbed demonstrations, its
# evaluation and the results table in $(DEMO)/report/), `make test` runs the tests.
# Both build .venv first when it is missing or pyproject.toml changed.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO   ?= demo_out
PYTEST_ARGS ?=
# the first train segment id of the demo dataset (evaluated when the recipe line runs)
FIRST_TRAIN = $$($(BIN)/python -c "from bcsac.sim.selection import split_segment_ids; \
	print(split_segment_ids('$(DEMO)/ds', 'train')[0])")

.PHONY: setup demo test lint bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	rm -rf $(DEMO)
	$(BIN)/bcsac synth $(DEMO)/logs --logs 12 --minutes 1 --format mcap --seed 0 --hazard-rate 6 \
		--set num_vehicles=6 --set num_days=2
	$(BIN)/bcsac ingest $(DEMO)/logs --out $(DEMO)/ds --workers 2
	$(BIN)/bcsac infer-actions $(DEMO)/ds --workers 2
	$(BIN)/bcsac validate $(DEMO)/ds
	$(BIN)/bcsac info $(DEMO)/ds
	$(BIN)/bcsac simulate $(DEMO)/ds
	$(BIN)/bcsac render $(DEMO)/ds $(FIRST_TRAIN) --policy idm --out $(DEMO)/scene.png
	$(BIN)/bcsac difficulty label $(DEMO)/ds --planner idm
	$(BIN)/bcsac difficulty train $(DEMO)/ds
	$(BIN)/bcsac difficulty score $(DEMO)/ds
	$(BIN)/bcsac bucket $(DEMO)/ds --top 10
	$(BIN)/bcsac simulate $(DEMO)/ds --split test --policy tracker --policy idm
	$(BIN)/bcsac train $(DEMO)/ds --algo bc --train-on all --steps 3000 --out $(DEMO)/runs/bc
	$(BIN)/bcsac evaluate $(DEMO)/runs/bc
	$(BIN)/bcsac report $(DEMO)/runs/bc --out $(DEMO)/report

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks experiments
	$(BIN)/ruff format --check src tests benchmarks experiments
	$(BIN)/mypy src

bench: $(STAMP)
	$(BIN)/python benchmarks/ingest.py
	$(BIN)/python benchmarks/inverse_dynamics.py
	$(BIN)/python benchmarks/simulator.py
	$(BIN)/python benchmarks/difficulty.py
	$(BIN)/python benchmarks/learner.py

clean:
	rm -rf $(DEMO) .pytest_cache .mypy_cache .ruff_cache
