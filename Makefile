# Two commands do all the set-up (see README.md):
#   make lab    create .venv if missing, install, open JupyterLab on notebooks/ (bundled data)
#   make test   the same install, then every test: unit tests, notebooks (nbval), browser tests
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.dsm-lite-installed
NBVAL  := --nbval-lax --nbval-sanitize-with tests/nbval_sanitize.cfg --nbval-cell-timeout=600

.PHONY: install lab app test test-fast notebooks bench clean

install: $(STAMP)

# torch is installed first and pinned. TORCH_INDEX=https://download.pytorch.org/whl/cpu takes the
# CPU build where PyPI's default would be a multi-GB CUDA build.
TORCH_INDEX ?=
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

# Jupyter refuses to run as root (containers, CI machines) unless told to.
ALLOW_ROOT := $(if $(filter 0,$(shell id -u)),--allow-root)

lab: install
	$(BIN)/jupyter lab --ServerApp.ip=127.0.0.1 --ServerApp.root_dir=notebooks $(ALLOW_ROOT)

# The editor as a page of its own (Voila), on 127.0.0.1 with a token like JupyterLab's; RUN=runs/x
# serves a run of `dsm-lite train` instead of the shipped models.
APP_PORT ?= 8866
app: install
	DSM_APP_RUN=$(RUN) $(BIN)/voila apps/editor.ipynb --no-browser --Voila.ip=127.0.0.1 --port=$(APP_PORT) --token

test: install
	$(BIN)/python -m pytest --durations=25 $(NBVAL) tests notebooks

test-fast: install
	$(BIN)/python -m pytest -m "not slow" tests

# Re-execute every notebook in place (stored outputs are what a reader sees; nbval checks them).
# Widget state is not stored: each live view leaves a static picture instead.
notebooks: install
	$(BIN)/jupyter nbconvert --to notebook --execute --inplace \
		--ExecutePreprocessor.store_widget_state=False notebooks/[0-9]*.ipynb

bench: install
	$(BIN)/python benchmarks/bench_spectral.py
	$(BIN)/python benchmarks/bench_dr.py
	$(BIN)/python benchmarks/bench_datasets.py
	$(BIN)/python benchmarks/bench_train.py
	$(BIN)/python benchmarks/bench_editing.py
	$(BIN)/python benchmarks/bench_scale.py

# Every result of the README ("Reproducing every result"), about 17.3 hours on 2 cores. Every step
# resumes where it stopped and writes each result file as soon as its run is scored, so the target
# can be started again after an interruption. Two lanes of one thread each where the work allows.
FIT_A := vgae-constant vgae-onecycle-3e-3 vgae-onecycle-identity vgae-onecycle-seed1 vgae-onecycle-mix \
         vgae-onecycle-1e-2 vgae-onecycle-batch8 vgae-onecycle-latent16 vgae-onecycle-kl0 vgae-onecycle-float64
FIT_B := vgae-onecycle dsm-onecycle dsm-constant vgae-onecycle-sigma dsm-onecycle-identity
PROBES := results/comparison/expressions/probes.json
PROBE := $(BIN)/dsm-lite evaluate --probe --protocol expressions --threads 1
SWEEP := $(BIN)/dsm-lite evaluate --all --threads 1 --rates-from $(PROBES)
.PHONY: results fit-a fit-b probes probes-a probes-b sweep-a sweep-b people ship
results: install
	$(MAKE) -j2 fit-a fit-b
	$(MAKE) -j2 probes-a probes-b
	$(MAKE) -j2 sweep-a sweep-b
	$(MAKE) people ship
fit-a: install
	$(BIN)/python benchmarks/bench_fit.py --rows $(FIT_A) --threads 1
fit-b: install
	$(BIN)/python benchmarks/bench_fit.py --rows $(FIT_B) --threads 1
probes: probes-a probes-b
probes-a: install
	$(PROBE) --models dsm
probes-b: install
	$(PROBE) --models vgae-euclidean vgae-standardised vgae-dr vgae-normalised-dr
# Two lanes over both protocols (five expressions per person; the paper's neutral faces, Tables 3
# and 4 only), each family at the rate probed on the five-expression data: every network's seed 0,
# then seeds 1 and 2 of DSM and its closest rival, and of DSM at gamma = 0.4 (the conditioning
# factor's verdict depends on them). No run is
# in both lanes; the lanes share only the per-network results files, read again before each write.
sweep-a: install
	$(SWEEP) --protocol expressions --seeds 0
	$(SWEEP) --protocol expressions --seeds 1 2 --models dsm-gamma0.4
	$(SWEEP) --protocol neutral --seeds 1 2 --models vgae-standardised
sweep-b: install
	$(SWEEP) --protocol neutral --seeds 0 --models dsm vgae-euclidean vgae-standardised vgae-dr vgae-normalised-dr
	$(SWEEP) --protocol expressions --seeds 1 2 --models dsm vgae-standardised
	$(SWEEP) --protocol neutral --seeds 1 2 --models dsm
people: install
	$(BIN)/dsm-lite evaluate --people --threads 2 --rates-from $(PROBES)
# the shipped models are the five-expression sweep's first seeds
ship: install
	$(BIN)/dsm-lite ship --force results/comparison/expressions/dsm/seed0 dsm-gamma1.0
	$(BIN)/dsm-lite ship --force results/comparison/expressions/dsm-gamma0.4/seed0 dsm-gamma0.4
	$(BIN)/dsm-lite ship --force results/comparison/expressions/vgae-standardised/seed0 baseline-euclidean-std

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
