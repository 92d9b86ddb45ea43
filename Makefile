# The two commands of the README: `make run` and `make test`. Both create .venv when missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint typecheck pytest browser bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@echo "installing auro and its dependencies into $(VENV) (first run only: about 2 minutes) ..."
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e ".[dev]"
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/auro up

test: lint typecheck pytest

lint: $(STAMP)
	$(BIN)/ruff check .

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP) browser
	$(BIN)/pytest

# tests/test_view.py draws the live view in headless Chromium, Debian's package: installed once.
browser:
	@command -v chromium >/dev/null || { echo "installing Debian's chromium for the live-view test (apt-get, about a minute)"; \
		apt-get update -qq && apt-get install -y -qq chromium >/dev/null; }

bench: $(STAMP)
	$(BIN)/python -m benchmarks.bus

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
