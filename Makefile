PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check ropecpd server app tests bench
	$(BIN)/ruff format --check ropecpd server app tests bench
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4

# every benchmark, each printing its figures beside the peers of the same run (about 45 minutes);
# one alone: make bench BENCH=cpd_speed
BENCH ?= cpd_speed track_real plan_accuracy sim_speed serve_load console_rate repeat
bench: $(STAMP)
	-$(BIN)/python -m pip install -q -e '.[dev,peers]' || echo "probreg did not install: its rows are skipped"
	@for b in $(BENCH); do echo "== bench/$$b.py"; $(BIN)/python bench/$$b.py || exit 1; done

run: $(STAMP)
	$(BIN)/ropecpd console

lint: $(STAMP)
	$(BIN)/ruff check ropecpd server app tests bench
	$(BIN)/ruff format --check ropecpd server app tests bench

clean:
	rm -rf $(VENV)
