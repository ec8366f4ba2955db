#!/usr/bin/env bash
# Installs everything (a virtual environment in .venv with every extra) and runs all tests:
# formatting, lint and type checks, `cargo test` for the Rust workspace, and pytest.
# Usage: ./scripts/test.sh [pytest arguments...]
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${UPLAM_VENV:-.venv}
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"$VENV/bin/python" -m pip install --quiet -e '.[all]'

cargo fmt --all -- --check
if cargo clippy --version >/dev/null 2>&1; then
  cargo clippy --workspace --all-targets --locked -- -D warnings
fi
cargo test --workspace --locked

"$VENV/bin/ruff" check python tests benches scripts
"$VENV/bin/ruff" format --check python tests benches scripts
# static types of the package (settings in pyproject.toml), and the .pyi stubs of the compiled
# extension against the extension itself
"$VENV/bin/mypy"
"$VENV/bin/python" -m mypy.stubtest uplam._core

set +e
"$VENV/bin/python" -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests"
  rc=0
fi
exit "$rc"
