#!/usr/bin/env bash
# Install the project with its test extras into .venv (created if missing) and run every test.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test]"
# Lint (pyproject.toml: [tool.ruff]) and check that the layers point one way ([tool.importlinter]).
.venv/bin/ruff check --quiet .
.venv/bin/lint-imports --no-cache --no-logo
# Compile the numba kernels once (cached afterwards) so no test's service process compiles.
.venv/bin/python -m tools.warm_kernels
exec .venv/bin/python -m pytest -q "$@"
