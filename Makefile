# The two set-up commands of the README:  `make demo`  and  `make test`.
# Each creates the virtual environment and installs what is missing, then runs.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PYTHON ?= python3

.PHONY: demo test lint system clean-venv

# System libraries that the open3d and gmsh wheels link (Debian/Ubuntu); skipped when present.
system:
	@bash .ci/system-deps.sh

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -U pip
	$(PY) -m pip install -q torch==2.13.0          # CPU build; a bare 'torch' pulls a multi-GB CUDA build
	$(PY) -m pip install -q -e '.[test,ray]'       # ray: the batch command's Ray engine (tests included)
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/virdo-est demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadgroup tests   # loadgroup: the tests of one xdist_group share a worker (one local Ray)

lint: $(STAMP)
	$(VENV)/bin/ruff check virdo_est replay calibration tests benchmarks
	$(VENV)/bin/mypy

clean-venv:
	rm -rf $(VENV)
