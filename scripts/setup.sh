#!/usr/bin/env bash
# Creates .venv/ with the pinned dependencies (all in pyproject.toml) and
# builds and installs this project (Rust core + Mitsuba plugin + Python
# package) into it. Incremental: a second run only rebuilds what changed.
set -euo pipefail
cd "$(dirname "$0")/.."

command -v cargo >/dev/null || { echo "error: cargo (Rust toolchain) is required: https://rustup.rs" >&2; exit 1; }
command -v c++ >/dev/null || { echo "error: a C++17 compiler (g++) is required" >&2; exit 1; }

# LLVM variants need libLLVM 19 (the wheels' LLVM variants crash with Debian's default LLVM 15).
if ! compgen -G "/usr/lib/*/libLLVM-19.so*" >/dev/null && ! compgen -G "/usr/lib/llvm-19/lib/libLLVM*.so*" >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    (apt-get update -qq && apt-get install -y -qq libllvm19 >/dev/null) \
      || echo "warning: could not install libllvm19; LLVM variants will not run" >&2
  else
    echo "note: install libLLVM 19 (e.g. apt-get install libllvm19) to use the LLVM variants" >&2
  fi
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
pip() { .venv/bin/python -m pip -q --disable-pip-version-check "$@"; }
# The build requirements, from pyproject.toml (built without isolation, so
# that rebuilds are incremental).
mapfile -t build_requires < <(.venv/bin/python -c 'import re; t = open("pyproject.toml").read(); print("\n".join(re.findall(r"\"([^\"]+)\"", re.search(r"(?m)^requires = \[(.*)\]", t).group(1))))')
pip install "${build_requires[@]}"
pip install --no-build-isolation ".[test]"
