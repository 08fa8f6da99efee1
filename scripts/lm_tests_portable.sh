#!/usr/bin/env bash
# The lm test suite once more on the portable kernels (issue 13: the path a CPU without AVX2
# takes), run from the test binaries that `cargo test --workspace` built.
#
# Why not `LLMCTRL_ISA=portable cargo test -p llmctrl-lm`: with `-p`, cargo resolves features
# for lm's dependencies alone, where serde_json lacks the `float_roundtrip` that tasks turns on,
# so serde_json, safetensors, candle and tokenizers are compiled a second time: minutes on a
# clean 2-core machine, for the same tests.
#
# Usage: scripts/lm_tests_portable.sh [TEST-HARNESS ARGS...]  (after `cargo test --workspace`;
# if the binaries are missing, `cargo test --no-run` builds them with the workspace's features)
set -euo pipefail
cd "$(dirname "$0")/.."
mapfile -t bins < <(cargo test --workspace --no-run --message-format=json | python3 -c '
import json, sys
for line in sys.stdin:
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if (m.get("reason") == "compiler-artifact" and m.get("executable")
            and m["profile"]["test"] and m["manifest_path"].endswith("crates/lm/Cargo.toml")):
        print(m["executable"])
')
if [ ${#bins[@]} -eq 0 ]; then
  echo "lm_tests_portable: cargo listed no test binary of crates/lm" >&2
  exit 1
fi
# cargo runs a test binary from its package's root; so do we.
cd crates/lm
for bin in "${bins[@]}"; do
  echo "== LLMCTRL_ISA=portable $(basename "$bin")"
  LLMCTRL_ISA=portable "$bin" "$@"
done
