PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup test demo bench lint clean device-wheels device-smoke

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

# make demo MODELS=path/to/models [OBJ=id]: the same demo on your meshes (a BOP models/
# folder, e.g. made with `hmapjax import-mesh`), in runs/demo-<its dataset's name>
MODELS ?=
OBJ ?=
DEMO := runs/demo

demo: setup
	$(PY) experiments/demo.py $(if $(MODELS),--models $(MODELS),--out $(DEMO)) $(if $(OBJ),--obj-id $(OBJ))

bench: setup
	$(PY) benchmarks/bench_dlt.py --scaling
	$(PY) benchmarks/bench_render.py

# The wheels the accelerator machine lacks (benchmarks/device/run.sh installs them there
# with pip --no-index; carry .device-wheels/ with the call). Pure-Python wheels, ~1 MB.
DEVICE_WHEELS := .device-wheels
device-wheels:
	mkdir -p $(DEVICE_WHEELS)
	python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
	  --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
	  -d $(DEVICE_WHEELS) "trimesh>=5.0,<5.3" "ml_collections>=1.1,<1.2"
	ls -l $(DEVICE_WHEELS)

# The device script at toy sizes on this CPU (also a slow test: tests/test_device_script.py).
device-smoke: setup
	PYTHON=$(PY) benchmarks/device/run.sh --cpu-smoke runs/device-smoke

lint: setup
	.venv/bin/ruff check src tests benchmarks experiments

clean:
	rm -rf .venv build src/*.egg-info .pytest_cache
