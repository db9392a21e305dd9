# Two entry points for a fresh clone: `make demo` and `make test`.
# Both create .venv if missing and install the package with the pinned CPU-safe versions.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m data.synthetic --out runs/demo-data --num-clips 48 --seed 0
	$(PY) -m data.synthetic --out runs/demo-heldout --num-clips 12 --seed 1
	rm -rf runs/demo  # a fresh run each time (a kept run directory would resume: train.resume=auto)
	$(PY) train/main.py --config configs/demo.yaml eval.shards=runs/demo-heldout eval.every_steps=20

test: $(STAMP)
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) runs
