#!/usr/bin/env bash
# Coverage-guided fuzzing (libFuzzer via cargo-fuzz) of the TensorFile
# parser and the whole table open path (fuzz/fuzz_targets/table_open.rs),
# from the seed corpus in fuzz/seeds/, with debug assertions on (the
# invariants the unsafe parts rely on are checked at every use). Runs on the
# stable toolchain without a sanitizer; --asan runs AddressSanitizer on the
# nightly toolchain (`rustup toolchain install nightly`), which also checks
# every unsafe read and write.
#   bash scripts/fuzz.sh            # 10^6 executions
#   bash scripts/fuzz.sh 50000      # a short run (CI)
#   bash scripts/fuzz.sh --asan 200000
# A crash, panic or hang (> 10 s) stops it with the input in fuzz/artifacts/.
set -euo pipefail
cd "$(dirname "$0")/.."
fuzz=(cargo fuzz run -s none)
if [ "${1:-}" = --asan ]; then
  fuzz=(cargo +nightly fuzz run -s address)
  shift
fi
runs="${1:-1000000}"
command -v cargo-fuzz >/dev/null || cargo install --locked cargo-fuzz@0.13.2
corpus="${TMPDIR:-/tmp}/pbrdf-fuzz-corpus"
mkdir -p "$corpus"
cd fuzz
"${fuzz[@]}" -O -a table_open "$corpus" seeds/table_open -- \
  -runs="$runs" -max_len=8192 -timeout=10 -print_final_stats=1 2>&1 | { grep -E "^(Done|stat::number_of_executed_units|stat::peak_rss|==|SUMMARY|thread|panicked)" || true; }
echo "fuzz: table_open ran $runs executions (sanitizer: ${fuzz[-1]}; debug assertions on) without a crash, panic or hang"
