# Fresh machine: `make demo` runs the main job, `make test` runs the test suite.
# Both build a local virtual environment in .venv first (torch pinned to the CPU build 2.13.0).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test demo demo-quick lint bench clean clean-cache

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(VENV)/bin/cmax demo --out demo_out

demo-quick: $(STAMP)
	$(VENV)/bin/cmax demo --quick --out demo_out

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) demo_out

# numba's on-disk cache (cache=True) keys a kernel on its own file only: a kernel that calls one from
# another module (cmax/fused_bfgs.py -> cmax/loss_kernels.py) keeps the old callee compiled in after that
# module changes. Run this after editing a kernel that others call.
clean-cache:
	find cmax eval learned -name '*.nbi' -delete -o -name '*.nbc' -delete
