#!/usr/bin/env bash
# The Python package's checks: build the wheel with maturin, install it into a fresh venv,
# run pytest against the `llmctrl` binary of the same tree.
#
# The build uses cargo's dev profile (the workspace's dependencies at opt-level 3, as in
# `cargo test`), so after `cargo test --workspace` only this crate and pyo3 compile.
# Environment: CARGO_TARGET_DIR (default: the workspace's target/), LLMCTRL_VENV (default:
# $CARGO_TARGET_DIR/python-venv), LLMCTRL_PY_PROFILE (default: dev; release for speed).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$repo/target}"
profile="${LLMCTRL_PY_PROFILE:-dev}"
venv="${LLMCTRL_VENV:-$CARGO_TARGET_DIR/python-venv}"

rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check "maturin>=1.9.4,<2" pytest

# The binary the tests compare with, from the same profile. With the python crate beside it,
# cargo resolves features as for maturin's build below (pyo3's macros turn on a feature of syn
# that every derive macro then sees), so the two share one build; `-p llmctrl-cli` alone
# would compile every crate that uses a derive macro twice. The test profile of `cargo test`
# inherits dev's settings (Cargo.toml), so after it only the python crate and pyo3 compile.
cargo build -q -p llmctrl-cli -p llmctrl-python --profile "$profile"
bin_dir=$([ "$profile" = dev ] && echo debug || echo "$profile")
export LLMCTRL_BIN="$CARGO_TARGET_DIR/$bin_dir/llmctrl"

# `pip install ./crates/python`, as a user would (the backend runs the venv's maturin);
# maturin reads the profile from MATURIN_PEP517_ARGS.
export PATH="$venv/bin:$PATH"
MATURIN_PEP517_ARGS="--profile $profile" \
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-build-isolation "$here"

# From outside the source tree, so the installed package is the one imported.
cd "$here/tests"
"$venv/bin/python" -m pytest -q -rs -p no:cacheprovider .
