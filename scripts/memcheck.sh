#!/usr/bin/env bash
# The C ABI's unit tests (rust/src/ffi: every entry point, its counts,
# handles and views) under Valgrind's memcheck, debug assertions on: each
# read and write through the raw pointers they take is checked, and a
# definite leak fails. (The stable toolchain has no AddressSanitizer;
# `bash scripts/fuzz.sh --asan` runs it on nightly.)
#   bash scripts/memcheck.sh
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v valgrind >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && apt-get install -y -qq valgrind >/dev/null
  else
    echo "error: memcheck needs valgrind (apt-get install valgrind)" >&2
    exit 1
  fi
fi
bin=$(cargo test --lib --no-run --message-format=json 2>/dev/null | python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and "rlib" in m["target"]["kind"]:
        print(m["executable"])')
[ -x "$bin" ] || { echo "error: no unit-test binary built" >&2; exit 1; }
valgrind -q --error-exitcode=1 --leak-check=full --errors-for-leak-kinds=definite --show-possibly-lost=no \
  "$bin" ffi:: --test-threads=1 2>&1 | tail -n 30
echo "memcheck: the C ABI's unit tests ran under valgrind without a memory error or a definite leak"
