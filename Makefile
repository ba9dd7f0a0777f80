# The two commands the README opens with.  Each creates .venv when missing and installs the
# project with its dev and ray extras; torch is pinned to the CPU build through constraints.txt.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test compile lint format benchmark clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev,ray]'
	touch $(STAMP)

# The kernels are compiled once here, before the work that runs them: the two test workers then
# load them instead of both compiling the same kernels at once.  A second run only loads them.
compile: $(STAMP)
	$(BIN)/rover-fdir compile

demo: compile
	$(BIN)/rover-fdir benchmark --quick --out out/benchmark

test: compile
	$(BIN)/python -m pytest -n 2 --dist loadfile -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

benchmark: $(STAMP)
	$(BIN)/python benchmarks/residual_suite.py
	$(BIN)/python benchmarks/env_throughput.py
	$(BIN)/python benchmarks/generation_backends.py
	$(BIN)/python benchmarks/residual_robustness.py --quick
	$(BIN)/python benchmarks/load_kinds.py --quick
	$(BIN)/python benchmarks/soak.py --quick

clean:
	rm -rf $(VENV) out .pytest_cache
