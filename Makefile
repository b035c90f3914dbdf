# The two commands of the README's quick start, and the setup step both call.
#   make demo   the main job on the bundled default
#   make test   every test (Rust and Python)
SHELL := /bin/bash

.PHONY: setup demo test bench

setup:
	@scripts/setup.sh

demo: setup
	ORT_DYLIB_PATH="$${ORT_DYLIB_PATH:-$$(scripts/setup.sh --ort-path)}" cargo run --release --quiet -- demo

test: setup
	ORT_DYLIB_PATH="$${ORT_DYLIB_PATH:-$$(scripts/setup.sh --ort-path)}" cargo test --workspace
	.venv/bin/python -m pytest -q python/tests

bench: setup
	ORT_DYLIB_PATH="$${ORT_DYLIB_PATH:-$$(scripts/setup.sh --ort-path)}" cargo bench
