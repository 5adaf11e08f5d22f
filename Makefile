# The two commands of the README. Both set up .venv first (fast when nothing changed).
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO_OUT ?= out/demo

.PHONY: setup demo test test-all
setup:
	@scripts/setup.sh

demo: setup
	$(PY) examples/end_to_end_demo.py --out $(DEMO_OUT)

test: setup
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -n 2 --dist loadgroup -q

test-all: setup
	$(PY) -m pytest -n 2 --dist loadgroup -q -m "slow or not slow"
