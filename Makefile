# The two commands of the README: `make demo` and `make test`. Both set up .venv when needed.
PY := .venv/bin/python

.PHONY: demo test setup
demo: setup
	$(PY) -m bathyslam run configs/synthetic.yaml

test: setup
	$(PY) -m ruff check bathyslam tests benchmarks scripts
	$(PY) -m pytest -q

setup:
	@bash scripts/setup.sh
