# voxcast — every target installs what it needs itself (virtual environment at .venv).
#   make demo   build, then run `voxcast demo` on the embedded default data
#   make test   build, then all Rust and Python tests
#   make bench  the long benchmarks (not part of `make test`)
#   make lint   rustfmt, clippy -D warnings, ruff

SHELL := /bin/bash
VENV  := .venv
PY    := $(VENV)/bin/python
RUST_SOURCES := $(shell find crates -name '*.rs' -o -name Cargo.toml) Cargo.toml pyproject.toml
PY_DEPS := "maturin>=1.16,<2" numpy tqdm pillow matplotlib pytest hypothesis ruff scipy \
           nibabel pynrrd pydicom pylibjpeg pylibjpeg-libjpeg pylibjpeg-openjpeg h5py "zarr>=3" \
           tensorstore tifffile xarray h5netcdf netCDF4 "dask[array]" \
           trimesh scikit-image vtk mypy

.PHONY: demo test test-rust test-python bench lint fmt build sysdeps clean

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(VENV)/.deps: Makefile | $(PY)
	$(PY) -m pip install -q $(PY_DEPS)
	touch $@

# The extension module, rebuilt when any Rust source changes.
$(VENV)/.built: $(VENV)/.deps $(RUST_SOURCES)
	@command -v cargo >/dev/null || { echo "cargo not found: install Rust (https://rustup.rs)"; exit 1; }
	VIRTUAL_ENV=$(abspath $(VENV)) PATH=$(abspath $(VENV))/bin:$$PATH $(VENV)/bin/maturin develop --release -q
	touch $@

build: $(VENV)/.built

# Debian packages the demo uses (best effort: the demo still runs without them).
sysdeps:
	@if [ ! -d /usr/share/mricron/templates ] && command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mricron-data) \
		|| echo "warning: could not install mricron-data; the demo will skip the MRI brain"; \
	fi

demo: build sysdeps
	$(VENV)/bin/voxcast demo --out out/demo

test: build sysdeps test-rust test-python

test-rust:
	cargo test --workspace --quiet

test-python: build
	$(PY) -m pytest -q tests/python

# Calibrates the disk once per machine (the tuned layout and the model use it), then runs the
# slicing benchmark on a 2 GB volume in /var/tmp (about 10 minutes, 16 GB of disk).
bench: build sysdeps
	@test -f "$${VOXCAST_DEVICE_PROFILE:-$$HOME/.config/voxcast/device.json}" || $(VENV)/bin/voxcast calibrate /var/tmp
	mkdir -p bench-out/slicing
	$(VENV)/bin/voxcast bench slicing --cold fadvise --workdir /var/tmp/voxcast-bench \
		--json bench-out/slicing/slicing.json --plots bench-out/slicing
	mkdir -p bench-out/iso
	$(VENV)/bin/voxcast bench iso --json bench-out/iso/iso.json --plots bench-out/iso
	mkdir -p bench-out/index
	$(VENV)/bin/voxcast bench index --cold fadvise --workdir /var/tmp/voxcast-bench/index \
		--json bench-out/index/index.json --plots bench-out/index
	mkdir -p bench-out/render
	$(VENV)/bin/voxcast bench render --json bench-out/render/render.json --plots bench-out/render

lint: build
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --quiet -- -D warnings
	$(VENV)/bin/ruff check python tests/python
	$(VENV)/bin/ruff format --check python tests/python
	$(PY) -m mypy.stubtest voxcast._native
	$(PY) -m mypy

fmt: $(VENV)/.deps
	cargo fmt --all
	$(VENV)/bin/ruff format python tests/python
	$(VENV)/bin/ruff check --fix python tests/python

clean:
	rm -rf target $(VENV) out bench-out
