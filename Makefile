# Two entry points for a fresh clone: `make demo` and `make test`.
# Both create .venv if missing and install the package with the pinned CPU-safe versions.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install clean rehearse-device lerobot-env test-multiprocess

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,lerobot]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m data.synthetic --out runs/demo-data --num-clips 48 --seed 0
	$(PY) -m data.synthetic --out runs/demo-heldout --num-clips 12 --seed 1
	rm -rf runs/demo  # a fresh run each time (a kept run directory would resume: train.resume=auto)
	$(PY) train/main.py --config configs/demo.yaml eval.shards=runs/demo-heldout eval.every_steps=20

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q --durations=20

# The multi-process tier (tests marked `multiprocess`) RUNS times in a row with LOAD processes each keeping a core
# busy (tests/stress.sh): 0 failures before a change to multi-process code lands.
RUNS ?= 5
LOAD ?= 1
test-multiprocess: $(STAMP)
	PY=$(PY) bash tests/stress.sh $(RUNS) $(LOAD)

# LeRobot's own environment (bench/lerobot_env.txt, installed exactly, --no-deps: lerobot 0.4.4 pins a torch older
# than this package's): bench/lerobot_act.py loads an exported set with LeRobotDataset and trains ACT on it, and
# tests/test_lerobot.py runs it there (.ci/run builds it; without it that one test skips, saying so). Its video
# decoding (torchcodec) needs FFmpeg's shared libraries: Debian's libavcodec59 & co (.ci/run installs them).
LEROBOTVENV := .venv-lerobot
LEROBOTSTAMP := $(LEROBOTVENV)/.installed

$(LEROBOTSTAMP): bench/lerobot_env.txt
	test -x $(LEROBOTVENV)/bin/python || $(PYTHON) -m venv $(LEROBOTVENV)
	$(LEROBOTVENV)/bin/python -m pip install --quiet --no-deps -r bench/lerobot_env.txt
	touch $(LEROBOTSTAMP)

lerobot-env: $(LEROBOTSTAMP)

# The device check rehearsed on this CPU with the GPU hosts' versions (not part of `make test`): a Python 3.12 venv
# with the image's pins (bench/gpu_image.txt: torch 2.11.0, transformers 5.17.0, accelerate 1.15.0, ...), the
# packages the image lacks only through the check's own offline install of .whl/ (bench/device_wheels.sh), then
# `DRY=1 bash bench/device_check.sh` end to end and the fast tests on those versions.
PYTHON312 ?= python3.12
GPUVENV := .venv-gpuimage
GPUSTAMP := $(GPUVENV)/.installed
GPUSITE := /tmp/xembody-site

$(GPUSTAMP): bench/gpu_image.txt bench/gpu_image_tests.txt
	test -x $(GPUVENV)/bin/python || $(PYTHON312) -m venv $(GPUVENV)
	$(GPUVENV)/bin/python -m pip install --quiet -r bench/gpu_image.txt -r bench/gpu_image_tests.txt
	touch $(GPUSTAMP)

rehearse-device: $(GPUSTAMP)
	bash bench/device_wheels.sh
	DRY=1 PY=$(GPUVENV)/bin/python SITE=$(GPUSITE) bash bench/device_check.sh
	PYTHONPATH=$(CURDIR):$(GPUSITE) WANDB_MODE=disabled $(GPUVENV)/bin/python -m pytest -q -p no:cacheprovider -m "not slow"

clean:
	rm -rf $(VENV) runs
