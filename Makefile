# Set-up and go. A fresh machine needs only Python 3.11 and make: every target creates the virtual
# environment if it is missing and installs the pinned dependencies from pyproject.toml.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: setup demo paper lint test faults toxiproxy bench mutation clean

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

# Mutation run over the core (docs/mutation.md), outside `make test`; long: the seven modules took about
# 75 minutes here, as four parallel runs on the loaded 2-core machine, and the last target (mtd/defender.py
# and the precision guard of mtd/resilient.py, 1,281 mutants) 26.5 minutes as one run with 2 children at
# load average 4 to 6.6 (docs/mutation.md).
# One module at a time, niced, MUTATION_JOBS forked children, each mutant under a CPU-time limit
# (pyproject [tool.mutmut]); then the score, killed / non-equivalent, from tools/mutation_score.py.
# MUTATION_TARGETS: one mutmut run per word, each a comma-separated list of mutmut name patterns
# (module.x_function, module.xǁClassǁmethod); of mtd/model.py the validation and file functions.
MUTATION_JOBS    ?= 2
# Not in the default list yet (docs/mutation.md): exclusion's covariance recursion, projections and
# matched test; of mtd/resilient.py the decoders and the ball. The ledger of mtd/filters.py (602
# mutants) took 4 minutes as one run.
MUTATION_TARGETS ?= mtd.detect.* mtd.schedule.* mtd.linalg.* \
  mtd.model.x__*,mtd.model.x?Model?*,mtd.model.x_save_model*,mtd.model.x_load_* \
  mtd.fusion.* \
  mtd.exclusion.x?ExclusionConfig?*,mtd.exclusion.x_c*,mtd.exclusion.x?CovarianceShare?*,$\
mtd.exclusion.x?ExclusionBank?__init__*,mtd.exclusion.x?ExclusionBank?_windows*,$\
mtd.exclusion.x?ExclusionBank?_glr*,mtd.exclusion.x?ExclusionBank?identify*,$\
mtd.exclusion.x?ExclusionBank?update_means*,mtd.exclusion.x?ExclusionBank?step*,$\
mtd.exclusion.x?ExclusionBank?evidence*,mtd.exclusion.x?ExclusionBank?restart*,$\
mtd.exclusion.x?ExclusionBank?skip_step*,mtd.exclusion.x?ExclusionBank?undo_covariance* \
  mtd.filters.x_kf_*,mtd.filters.x_predict_*,mtd.filters.x__gain_and_factor*,mtd.filters.x_joseph*,$\
mtd.filters.x?CentralKF?*,mtd.filters.x_central_gain*,mtd.filters.x_local_gain*,mtd.filters.x?ReducedFilter?* \
  mtd.filters.x?CrossCovarianceLedger?*,mtd.filters.x_reduce_*,mtd.filters.x_with_input*,mtd.filters.x_warmup_spread* \
  mtd.defender.*,mtd.resilient.x?PrecisionGate?*,mtd.resilient.x_robust_alarms*,mtd.resilient.x_precision_margin*
MUTATION_STAMP   := $(VENV)/.mutation-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

$(MUTATION_STAMP): $(STAMP)
	PYTHONWARNINGS=ignore $(BIN)/python -m pip install --quiet -e '.[test,mutation]'
	@touch $@

mutation: $(MUTATION_STAMP)
	rm -rf mutants
	@set -f; for target in $(MUTATION_TARGETS); do \
	  echo "== mutmut run $$target"; \
	  OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \
	    nice -n 10 $(BIN)/mutmut run --max-children $(MUTATION_JOBS) $$(echo "$$target" | tr , ' ') || exit 1; \
	done
	$(BIN)/python tools/mutation_score.py --quiet

clean:
	rm -rf runs .pytest_cache .hypothesis mutants
