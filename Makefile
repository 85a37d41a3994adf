# Two commands on a fresh machine (python3 and make present): `make demo`, `make test`.
# Each bootstraps the virtual environment it needs.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench bench-vehicle clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/airbrake-diag demo --out-dir demo_out

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_model.py

# The whole vehicle's figures (issue 10): kernel vs C, per-wheel detection and replay speed,
# the live daemon on the tractor-trailer's contract. About 6 minutes here.
bench-vehicle: $(STAMP)
	$(BIN)/python benchmarks/bench_vehicle_kernel.py
	$(BIN)/python benchmarks/bench_vehicle.py
	$(BIN)/python benchmarks/bench_live.py --vehicle configs/vehicle_tractor_trailer.toml --seconds 30

clean:
	rm -rf $(VENV) demo_out
