# Two commands do all the set-up on a fresh machine (Python >= 3.10 and pip only):
#   make demo   - create .venv, install trbvh[test,eval], run `trbvh demo` on the built-in scenes
#   make test   - create .venv, install trbvh[test,eval], run ruff and the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[test,eval]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/trbvh demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
