# Two entry points for a fresh machine; both create or reuse the virtual environment.
#   make demo   generate the procedural world and run the demo on it
#   make test   run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export HF_HUB_OFFLINE ?= 1

.PHONY: demo test lint docs venv browser towers

venv: $(STAMP)

$(STAMP): pyproject.toml requirements/constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c requirements/constraints.txt -e '.[dev,bev]'
	$(BIN)/python -m pip install --quiet --no-deps -c requirements/constraints.txt nuscenes-devkit
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/hybrid-depth demo --out runs/demo

# The web demo's browser test drives Debian's Chromium (/usr/bin/chromium); install it if missing.
browser:
	@command -v chromium >/dev/null || { \
	  echo "make: the web demo's browser test drives Chromium, which is missing: installing it with apt-get"; \
	  apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium; }

test: $(STAMP) browser
	$(BIN)/python -m pytest -n 2 --dist loadgroup -q

# Rebuilds the world-pretrained towers the package ships (about 25 minutes on 2 CPU cores):
# each pretraining's run in runs/towers_<tower>, its tower and card copied into the package.
WORLD_TOWERS := src/hybriddepth/models/towers/world
towers: $(STAMP)
	for tower in resnet clip dino; do \
	  $(BIN)/hybrid-depth pretrain-towers $$tower --out runs/towers_$$tower && \
	  cp runs/towers_$$tower/tower.safetensors $(WORLD_TOWERS)/$$tower.safetensors && \
	  cp runs/towers_$$tower/card.json $(WORLD_TOWERS)/$$tower.json || exit 1; \
	done

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict   # the site, into site/
