#!/usr/bin/env bash
# Prepares .device/ (git-ignored) for scripts/device_check.sh on a GPU
# machine that has Python 3.12 but no Mitsuba and no network: the pinned
# mitsuba and drjit wheels for CPython 3.12, unpacked, plus this checkout's
# installed pbrdf_mitsuba package (the Rust core and the plugin built here,
# x86-64), as one xz archive small enough to travel with the tree (< 64 MiB).
#   bash scripts/device_bundle.sh     # after scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
pkg=$($PY -c 'import os, pbrdf_mitsuba; print(os.path.dirname(pbrdf_mitsuba.__file__))')
pins=$(grep -o '"mitsuba==[^"]*"\|"drjit==[^"]*"' pyproject.toml | sort -u | tr -d '"' | tr '\n' ' ')
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
$PY -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d "$tmp/whl" $pins
mkdir -p "$tmp/site"
for w in "$tmp"/whl/*.whl; do $PY -m zipfile -e "$w" "$tmp/site"; done
# The package as installed here, without the renamed copy of the plugin
# (replace/) and caches.
cp -r "$pkg" "$tmp/site/pbrdf_mitsuba"
rm -rf "$tmp/site/pbrdf_mitsuba/replace"
find "$tmp/site" -name __pycache__ -prune -exec rm -rf {} +
mkdir -p .device
tar -C "$tmp/site" -cf - . | xz -T0 -6 > .device/site.tar.xz
echo "device_bundle: .device/site.tar.xz $(du -h .device/site.tar.xz | cut -f1) ($pins)"
