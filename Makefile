# All set-up happens here: a fresh machine needs nothing but Python 3.10+.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed
TORCH  ?= torch==2.13.0
# where torch comes from: empty = the default index (the CPU build here); for a GPU machine e.g.
# make install VENV=.venv-cuda TORCH_INDEX=https://download.pytorch.org/whl/cu128
TORCH_INDEX ?=
export MPLBACKEND := Agg

.PHONY: install test test-slow demo weights bench gpu-check clean

install: $(STAMP)

# torch first and pinned (the CPU build on this disk); every later step sees it
# already satisfied, so nothing can pull a multi-GB CUDA build of another version.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet "$(TORCH)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(PIP) install --quiet -e ".[dev,onnx,viewer]"
	$(PY) -c "import torch, transfusionodom; print('torch', torch.__version__, '| transfusionodom', transfusionodom.__version__)"
	touch $(STAMP)

test: $(STAMP)
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

demo: $(STAMP)
	$(VENV)/bin/tfodom demo --out runs/demo

# the shipped weights (weights/): the demo's recipe with a long budget on training worlds of seed
# WEIGHTS_SEED (test worlds WEIGHTS_SEED + 1000, never the demo's 1007), WEIGHTS_WORLDS of them (the demo: 16);
# ~WEIGHTS_MINUTES on a 2-core CPU, ~10 GB under runs/weights
WEIGHTS_SEED    ?= 21
WEIGHTS_WORLDS  ?= 40
WEIGHTS_MINUTES ?= 60
weights: $(STAMP)
	$(VENV)/bin/tfodom demo --out runs/weights --seed $(WEIGHTS_SEED) --train-worlds $(WEIGHTS_WORLDS) --minutes $(WEIGHTS_MINUTES) --real none --weights none --fresh
	$(VENV)/bin/tfodom weights --run runs/weights --out weights

bench: $(STAMP)
	$(VENV)/bin/tfodom bench --what all

# on a CUDA machine (install the CUDA build of torch first, README): ~3-5 min; elsewhere one line, exit 0
gpu-check: $(STAMP)
	$(VENV)/bin/tfodom bench --what gpu --out runs/gpu-check.json

clean:
	rm -rf $(VENV) runs .pytest_cache
