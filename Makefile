# DeepSim developer entry points. Every target builds the virtual environment it needs.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
SHARED ?= ../shared
OUT ?= out

.PHONY: venv lint format test demo eval bench bench-scale serve train-msaff screenshots lock clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,bench,training,scale]'
	touch $@

venv: $(VENV)/.installed

# the service alone needs no torch: its own small environment
SERVE_VENV ?= .venv-serve
$(SERVE_VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(SERVE_VENV)
	$(SERVE_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(SERVE_VENV)/bin/python -m pip install --quiet -e .
	touch $@

serve: $(SERVE_VENV)/.installed
	$(SERVE_VENV)/bin/deepsim serve

# ruff (lint and format check) and mypy, both configured in pyproject.toml; then the docs check
# (links, the README's commands, dated figures: tools/check_docs.py)
lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(PY) -m tools.check_docs

format: venv
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

# the numba kernels compiled into their disk cache first: the service's workers load them at start
test: lint
	$(VENV)/bin/deepsim warmup
	$(PY) -m pytest -q tests

demo: venv
	$(PY) -m benchmarks.make_demo_pair $(OUT)/demo
	$(VENV)/bin/deepsim match $(OUT)/demo/left.tif $(OUT)/demo/right.tif --out $(OUT)/demo/result --disp-min -12 --disp-max 14 --model ncc
	@echo "outputs in $(OUT)/demo/result"

# the README's pictures: a preview of cones (NCC) and the web page, shot by its browser test
screenshots: venv
	$(VENV)/bin/deepsim match $(SHARED)/data/middlebury-v2/cones/imL.png $(SHARED)/data/middlebury-v2/cones/imR.png \
	  --out $(OUT)/cones --disp-min 0 --disp-max 58 --model ncc --quiet
	mkdir -p docs/images
	cp $(OUT)/cones/preview.png docs/images/preview-cones.png
	DEEPSIM_ARTEFACTS=docs/images $(PY) -m pytest -q tests/api/test_page.py

# the service image's pinned, hashed dependency set (the Dockerfile installs it); rerun after
# changing the dependencies in pyproject.toml
lock: venv
	$(VENV)/bin/python -m pip install --quiet pip-tools
	$(VENV)/bin/pip-compile --quiet --extra scale --generate-hashes --strip-extras --allow-unsafe \
	  --no-emit-index-url --no-emit-find-links -o requirements/service.lock pyproject.toml

eval: venv
	$(PY) -m benchmarks.eval_middlebury --data $(SHARED)/data/middlebury-v2 --validation \
	  --models ncc msaff/cosine:paper msaff/cosine:0 fusion:paper fusion:0

bench: venv
	$(PY) -m pip install --quiet -e '.[peers]'
	$(PY) -m benchmarks.sgm_throughput
	$(PY) -m benchmarks.end_to_end
	$(PY) -m benchmarks.view_threads
	$(PY) -m benchmarks.peers
	$(PY) -m benchmarks.allocator
	$(PY) -m benchmarks.learned_speed
	$(PY) -m benchmarks.memory_large
	$(PY) -m benchmarks.http_load

bench-scale: venv   # needs redis-server on PATH
	$(PY) -m benchmarks.batch_scale

train-msaff: venv
	mkdir -p runs
	nohup sh -c '$(PY) -m training train --config training/configs/msaff.toml --out runs/msaff-cpu && \
	  $(PY) -m training train --config training/configs/msaff-finetune.toml --out runs/msaff-ft --set "init=\"runs/msaff-cpu/last.pt\"" && \
	  $(PY) -m training train --config training/configs/msaff-boundary.toml --out runs/msaff-bd --set "init=\"runs/msaff-ft/last.pt\"" && \
	  $(PY) -m training train --config training/configs/msaff-boundary2.toml --out runs/msaff-bd2 --set "init=\"runs/msaff-bd/last.pt\""' \
	  > runs/msaff.log 2>&1 &
	@echo "training in the background, four runs in a row (base, hard negatives, boundary negatives twice): tail -f runs/msaff.log (rerun to resume); the shipped weights are runs/msaff-bd2/step1200.pt"

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
