#!/usr/bin/env bash
# Sets up .venv if needed, then runs all checks and tests: the style checks
# (rustfmt, clippy, ruff), the Rust tests (including the check that
# include/pbrdf.h is what cbindgen generates) and pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo fmt --check
cargo clippy --release --all-targets -- -D warnings
.venv/bin/ruff check python python_tests bench fuzz tools
cargo test --release --workspace
.venv/bin/python -m pytest -q -rs python_tests "$@"
