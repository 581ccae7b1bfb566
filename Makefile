# Two commands a newcomer needs: `make run` (install, start the service) and `make test` (install, run the tests).
# Each creates its own virtual environment in .venv on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: run test install bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	rm -f $(VENV)/.installed-* && touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/posegraphd serve

# One worker per core; worksteal balances the few long verifier tests (tens of seconds each) against the rest.
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist worksteal

bench: $(STAMP)
	$(BIN)/python benchmarks/ingest.py --dataset intel --dataset garage --dataset manhattan --dataset sphere2500 --dataset w10000 --json out/bench/ingest.json

lint: $(STAMP)
	$(BIN)/python -m ruff check backend api frontends posegraphd benchmarks tests

clean:
	rm -rf $(VENV) out .pytest_cache
