# Fresh machine: `make demo` runs the main job, `make test` runs the test suite.
# Both build a local virtual environment in .venv first (torch pinned to the CPU build 2.13.0).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test demo lint bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(VENV)/bin/cmax solve tests/data/davis346_sample.npz --sensor-size 260 346 --window-ms 30 --jobs 2 \
		--out demo_out/davis346_flow.h5 --overwrite --figure demo_out/davis346_before_after.png

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) demo_out
