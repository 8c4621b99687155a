# The two commands a new user runs are `make demo` and `make test`; both install what they need.
VENV   ?= .venv
PYTHON ?= python3
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: setup lint test demo bench generated clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest -q

demo: setup
	$(VENV)/bin/tiltgen demo

# Side-by-side ratios in one run; the solver bench adds the default configuration's mp-QP. (The C
# bench times an example partition: no search tree is buildable for the tiltrotor's yet.)
bench: setup
	$(VENV)/bin/tiltgen mpqp --out out/default/mpqp.npz
	TILTGEN_BENCH_MPQP=out/default/mpqp.npz $(PY) -m bench

# The C for the default configuration, committed for firmware engineers (tests check it is current).
generated: setup
	$(VENV)/bin/tiltgen synth --out out/default
	$(VENV)/bin/tiltgen emit-c out/default --out generated --real float --search sequential

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
