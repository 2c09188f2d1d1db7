PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup test demo bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# Two workers (the suite is mostly XLA compiles, one core each); a file's tests share a
# worker, so module fixtures (the demo run of tests/test_pipeline.py) are built once.
test: setup
	$(PY) -m pytest -n 2 --dist loadfile

DEMO := runs/demo

demo: setup
	$(PY) experiments/demo.py --out $(DEMO)

bench: setup
	$(PY) benchmarks/bench_dlt.py --scaling
	$(PY) benchmarks/bench_render.py

lint: setup
	.venv/bin/ruff check src tests benchmarks experiments

clean:
	rm -rf .venv build src/*.egg-info .pytest_cache
