# One command runs every test: Rust core (cargo test) and the Python package (pytest).
PYTHON ?= python3

.PHONY: test test-rust test-python develop bench lint

test: test-rust test-python

test-rust:
	cargo test --release -p ipfn-core

test-python:
	$(PYTHON) -m pytest -q tests

# Rebuild the extension in place while developing (editable install).
develop:
	$(PYTHON) -m pip install --no-build-isolation --no-deps -e .

lint:
	cargo fmt --all -- --check
	cargo clippy --release --all-targets -- -D warnings
	$(PYTHON) -m ruff check python tests benches
