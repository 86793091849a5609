#!/usr/bin/env bash
# Sets up .venv if needed, then runs all tests: Rust (including the check
# that include/pbrdf.h is what cbindgen generates) and pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo test --release --workspace
.venv/bin/python -m pytest -q -rs python_tests "$@"
