# The two commands a new user runs are `make demo` and `make test`; both install what they need.
VENV   ?= .venv
PYTHON ?= python3
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: setup lint test demo bench fuzz pil generated clean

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

# 10^6 hostile inputs per search under AddressSanitizer and UBSan, in double and (where emit_c
# accepts it) float: the default configuration's partition and two examples; prints the counts.
fuzz: setup
	$(VENV)/bin/tiltgen synth --out out/default
	$(PY) tests/fuzz_c.py --partition out/default -n 1000000

# Processor in the loop: the default configuration's law on an emulated Cortex-M7 and Cortex-M4
# (QEMU), 80 s of flight each; the table goes to out/pil/pil.md.
pil: setup
	$(VENV)/bin/tiltgen synth --out out/default
	$(VENV)/bin/tiltgen pil out/default --out out/pil

# Side-by-side ratios in one run, on the default configuration's mp-QP and partition (synthesised
# by fuzz; the C bench adds 20 s closed-loop flights per mass case to the box states).
bench: fuzz
	TILTGEN_BENCH_MPQP=out/default/mpqp.npz TILTGEN_BENCH_PARTITION=out/default \
	TILTGEN_BENCH_FLIGHT=20 $(PY) -m bench

# The C for the default configuration, committed for firmware engineers (tests check it is current).
generated: setup
	$(VENV)/bin/tiltgen synth --out out/default
	$(VENV)/bin/tiltgen emit-c out/default --out generated
	cp out/default/mpqp.npz tests/data/default_mpqp.npz

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
