PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup test demo bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: setup
	$(PY) -m pytest

demo: setup
	$(PY) benchmarks/bench_dlt.py

bench: setup
	$(PY) benchmarks/bench_dlt.py --scaling

lint: setup
	.venv/bin/ruff check src tests benchmarks

clean:
	rm -rf .venv build src/*.egg-info .pytest_cache
