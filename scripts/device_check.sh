#!/usr/bin/env bash
# The checks that need a GPU (bench/device_check.py): the float32 kernels
# against the core and the float64 reference, gradients against finite
# differences, render parity with the CPU reference, and throughput, in
# cuda_ad_spectral_polarized and cuda_ad_rgb. At most 8 minutes.
#
# On the GPU machine (device tool; prepare the bundle here first with
# scripts/device_bundle.sh, then carry .device):
#   bash scripts/device_check.sh            # results in $OUT (or out/device_check)
# Here, as a dry run of the same checks on the LLVM variants:
#   bash scripts/device_check.sh --local
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-out/device_check}
mkdir -p "$out"
if [ "${1:-}" = "--local" ]; then
    py=.venv/bin/python
    backend=llvm
else
    [ -f .device/site.tar.xz ] || { echo "device_check: .device/site.tar.xz is missing: run scripts/device_bundle.sh here and carry .device" >&2; exit 2; }
    mkdir -p /tmp/pbrdf_site
    xz -dc .device/site.tar.xz | tar -C /tmp/pbrdf_site -xf -
    export PYTHONPATH=/tmp/pbrdf_site
    py=python3
    backend=cuda
fi
PYTHONUNBUFFERED=1 timeout 470 "$py" bench/device_check.py --backend "$backend" --out "$out" 2>&1 | tee "$out/log.txt"
