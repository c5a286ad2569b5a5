PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# pytest-xdist workers for `make test` (0: one process, in the collected order).
TEST_WORKERS ?= 2

.PHONY: run test lint bench paper batch-demo clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,dask]'
	$(BIN)/python -m pip install --quiet --no-deps 'MAVProxy>=1.8.75'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/cap-swarm run configs/demo.yaml

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_batch.py
	$(BIN)/python benchmarks/bench_sim.py
	$(BIN)/python benchmarks/bench_swarm.py
	$(BIN)/python benchmarks/bench_hello_auth.py

batch-demo: $(STAMP)
	$(BIN)/cap-batch run configs/demo-batch.yaml --out logs/demo-batch --workers 2

paper: $(STAMP)
	$(BIN)/cap-batch run configs/paper.yaml --out logs/paper --workers 2
	$(BIN)/cap-batch plot logs/paper

clean:
	rm -rf $(VENV) build *.egg-info
