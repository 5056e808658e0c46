# oed: reproducible pipeline. `make all` runs the reference study, `make test` the tests.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
OED    := $(VENV)/bin/oed
STAMP  := $(VENV)/.installed
STUDY  ?= studies/priess2015.yaml
NAME   := $(basename $(notdir $(STUDY)))
OUT    := results/$(NAME)
# the model file the study names (its `model:` field, relative to the study file)
MODEL_FIELD := $(shell sed -nE "s/^model:[[:space:]]*[\"']?([^\"'[:space:]\#]+).*/\1/p" $(STUDY))
MODEL  := $(if $(filter /%,$(MODEL_FIELD)),$(MODEL_FIELD),$(dir $(STUDY))$(MODEL_FIELD))
SRC    := $(shell find oed -name '*.py')

.PHONY: all test test-slow docs bench bench-robust noise-sweep sequential population population-bound clean model fim prelim design trials table

# the whole chain: preliminary fit -> optimize -> simulated trials -> variance table
all: model fim table

# --no-compile: Python writes the bytecode of what it imports on first use, instead of pip
# compiling every file of every dependency at install time (about a minute less)
# and it must be allowed to: where the environment sets PYTHONDONTWRITEBYTECODE, every command,
# test worker and trial worker would compile pandas, scipy and matplotlib from source again
# (about 3 s each; 4 s instead of 1 s for `oed model`)
unexport PYTHONDONTWRITEBYTECODE

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --no-compile -e '.[test]'
	touch $(STAMP)

# the tests (a few minutes); `make test-slow` runs the end-to-end ones (marked slow), CI both
test: $(STAMP)
	MPLBACKEND=Agg $(PY) -m pytest -q -n auto -m "not slow"

test-slow: $(STAMP)
	MPLBACKEND=Agg $(PY) -m pytest -q -n auto -m slow

# the documentation site (docs/, mkdocs.yml) into site/; the docs extra is installed once
DOCS_STAMP := $(VENV)/.docs-installed
$(DOCS_STAMP): pyproject.toml $(STAMP)
	$(PY) -m pip install --quiet --no-compile -e '.[docs]'
	touch $(DOCS_STAMP)

docs: $(STAMP) $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir site

bench: $(STAMP)
	MPLBACKEND=Agg $(PY) benchmarks/run.py
	$(PY) benchmarks/nonlinear_fit.py
	$(PY) benchmarks/fit_convergence.py

# the four inputs across motor-noise levels (0.3x, 1x, 3x the study's density and the one of
# a 10 % remnant under the PRBS), NOISE_MC Monte-Carlo trials each: results/NAME/noise_sweep/
NOISE_MC ?= 50
noise-sweep: $(STAMP)
	MPLBACKEND=Agg $(PY) benchmarks/noise_sweep.py --study $(STUDY) --monte-carlo $(NOISE_MC)

# cost of a robust design against the number of prior samples K (benchmarks/robust.py)
bench-robust: $(STAMP)
	$(PY) benchmarks/robust.py --study $(STUDY)

# sequential redesign on the study's virtual subject (3 rounds after a PRBS trial), against
# repeating u* and the PRBS: a Monte-Carlo of SEQ_REPLICATES noise realizations of the whole
# loop (paired across the strategies), D criterion (with T the prior does not change the design)
SEQ_REPLICATES ?= 30
SEQ_CRITERION ?= D
sequential: $(OUT)/sequential/summary.json
$(OUT)/sequential/summary.json: $(STAMP) $(STUDY) $(MODEL) $(SRC)
	MPLBACKEND=Agg $(OED) sequential $(STUDY) --rounds 3 --criterion $(SEQ_CRITERION) \
		--replicates $(SEQ_REPLICATES) --no-progress

# the population comparison: 50 virtual subjects drawn from the study's prior, the PRBS,
# PRTS and multisine, the local designs (nominal, each subject's theta_hat), the robust
# designs and the prelim-then-robust route, 3 noisy trials per subject and design.
# POP_FLAGS: the shared designs stop after 60 iterations and the runs that start from
# another design (per-subject designs, the covers' later rounds) after 10 (a subject's
# criterion at its truth within 2 % of 20 iterations', at 0.72 of the time); each
# subject's posterior cover has 20 draws
SUBJECTS ?= 50
POP_TRIALS ?= 3
POP_FLAGS ?= --design-iterations 60 --restart-iterations 10 --route-cover 20
population: $(OUT)/population/summary.json
$(OUT)/population/summary.json: $(STAMP) $(STUDY) $(MODEL) $(SRC)
	MPLBACKEND=Agg $(OED) population $(STUDY) --subjects $(SUBJECTS) --trials $(POP_TRIALS) \
		$(POP_FLAGS)

# the oracle bound beside it: the worst-case design over the population's own parameters
# (what one input that keeps every subject inside the stops can give the worst subject)
population-bound: $(OUT)/population_bound.json
$(OUT)/population_bound.json: $(OUT)/population/summary.json
	$(PY) benchmarks/population_bound.py --study $(STUDY)

model: $(OUT)/model.json
$(OUT)/model.json: $(STAMP) $(MODEL) $(SRC)
	mkdir -p $(OUT)
	$(OED) model $(MODEL) --json --out $@

fim: $(OUT)/fim_prbs.json
$(OUT)/fim_prbs.json: $(STAMP) $(STUDY) $(MODEL) $(SRC)
	mkdir -p $(OUT)
	$(OED) fim $(STUDY) --json --out $@

prelim: $(OUT)/prelim/theta_hat.json
$(OUT)/prelim/theta_hat.json: $(STAMP) $(STUDY) $(MODEL) $(SRC)
	$(OED) prelim $(STUDY)

design: $(OUT)/design/summary.json
$(OUT)/design/summary.json: $(OUT)/prelim/theta_hat.json
	$(OED) design $(STUDY)

trials: $(OUT)/trials/estimates.csv
$(OUT)/trials/estimates.csv: $(OUT)/design/summary.json
	$(OED) trials $(STUDY)

table: $(OUT)/table/variance.csv
$(OUT)/table/variance.csv: $(OUT)/trials/estimates.csv
	$(OED) table $(STUDY)

clean:
	rm -rf $(VENV) .pytest_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
