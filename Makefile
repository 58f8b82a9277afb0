# Two commands do all the set-up (see README.md):
#   make lab    create .venv if missing, install, open JupyterLab on notebooks/ (bundled data)
#   make test   the same install, then every test: unit tests, notebooks (nbval), browser tests
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.dsm-lite-installed
NBVAL  := --nbval-lax --nbval-sanitize-with tests/nbval_sanitize.cfg --nbval-cell-timeout=600

.PHONY: install lab test test-fast notebooks bench train-shipped clean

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

# Train (or resume) the three shipped models one after another in runs/ and ship each
# (dsm_lite/pretrained/NAME.pt and .json); hours on two cores. Each run continues exactly where it
# stopped. Epoch budgets from the validation curves (README, "Shipped models").
SHIPPED := dsm-gamma1.0:--gamma=1.0:110 dsm-gamma0.4:--gamma=0.4:110 baseline-euclidean-std:--model=baseline:120
train-shipped: install
	for spec in $(SHIPPED); do name=$${spec%%:*}; rest=$${spec#*:}; flag=$${rest%%:*}; epochs=$${rest#*:}; \
	  $(BIN)/dsm-lite train --out runs/$$name --resume $$flag --n-meshes 1000 --lr 1e-3 --epochs $$epochs \
	    --threads 2 --quiet && $(BIN)/dsm-lite ship runs/$$name $$name || exit 1; done

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
