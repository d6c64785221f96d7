# Set-up and go. A fresh machine needs only Python 3.11 and make: every target creates the virtual
# environment if it is missing and installs the pinned dependencies from pyproject.toml.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: setup demo paper lint test faults toxiproxy bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,dev]'
	@rm -f $(VENV)/.installed-*
	@touch $@

# The main job: the distributed demo (deploy/paper.toml in real time, then runs/demo/summary.json).
demo: $(STAMP)
	$(BIN)/python -m deploy.demo

paper: $(STAMP)
	$(BIN)/mtd experiment paper --kappa 2 0.5 1 5 --out runs/paper

# Static checks: ruff (its defaults, complexity and bugbear; pyproject.toml) over the repository, and
# mypy --strict over the library.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy --strict mtd/

# The static checks first, then Debian's headless Chromium for the console's browser test (tolerant:
# without it that test skips), then the tests.
test: lint
	-@sh tools/install_chromium.sh
	$(BIN)/python -m pytest -q

# Fault-injection suite only (tests/faults): prints the results table, writes runs/faults/results.json.
# Toxiproxy is built first when Go can build it; otherwise the link-fault tests skip and say why.
faults: $(STAMP)
	-@sh tools/install_toxiproxy.sh
	$(BIN)/python -m pytest -q tests/faults

toxiproxy:
	sh tools/install_toxiproxy.sh

bench: $(STAMP)
	$(BIN)/python -m bench.core

clean:
	rm -rf runs .pytest_cache .hypothesis
