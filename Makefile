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
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	-$(BIN)/python -m pip install -q '.[peers]' || echo "probreg did not install: its rows are skipped"
	$(BIN)/python bench/cpd_speed.py

run: $(STAMP)
	$(BIN)/ropecpd console

lint: $(STAMP)
	$(BIN)/ruff check ropecpd server app tests bench

clean:
	rm -rf $(VENV)
