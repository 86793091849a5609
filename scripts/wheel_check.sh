#!/usr/bin/env bash
# Builds the wheel (`pip wheel .`), installs it into a fresh virtual
# environment (not the source tree), and renders the demo scene from
# another folder with the installed `pbrdf-render`: what a user who installs
# the package gets.
set -euo pipefail
cd "$(dirname "$0")/.."
root="$PWD"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
.venv/bin/python -m pip wheel -q --disable-pip-version-check --no-build-isolation --no-deps -w "$tmp/dist" .
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check "$tmp"/dist/pbrdf_mitsuba-*.whl
cd "$tmp"
"$tmp/venv/bin/pbrdf-render" "$root/scenes/sphere.xml" --res 16 --spp 4 --out "$tmp/demo"
test -s "$tmp/demo.exr" && test -s "$tmp/demo.png"
# Every console script is installed and starts.
for cmd in pbrdf-rig pbrdf-table pbrdf-testing; do "$tmp/venv/bin/$cmd" --help > /dev/null; done
"$tmp/venv/bin/python" -c "import pbrdf_mitsuba, os; assert not pbrdf_mitsuba.plugin_dir().startswith('$root'), pbrdf_mitsuba.plugin_dir()"
echo "wheel check: $(basename "$tmp"/dist/*.whl) installs into a fresh environment, its commands start and pbrdf-render renders the demo"
