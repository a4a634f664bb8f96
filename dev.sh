#!/usr/bin/env bash
# One entry point for a fresh machine with Python 3.11+:
#   bash dev.sh demo    the main job (simulated plant + estimator, see README)
#   bash dev.sh test    the whole test suite (lint, types, tests)
#   bash dev.sh bench   the paper-reproduction benchmark
# It creates ./.venv and installs the project into it on first use (and again
# whenever pyproject.toml changes).
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=".venv/.stamp-$(sha1sum pyproject.toml | cut -c1-12)"
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
  # setuptools' note on editable installs ("folders with the same name as your package")
  # is about this very layout, and only alarms a newcomer
  # (a machine whose pip configuration names package indexes that hold only some
  # packages makes pip warn once per package it looked up there: noise, not a problem)
  PYTHONWARNINGS="${PYTHONWARNINGS:+$PYTHONWARNINGS,}ignore:Editable installation" \
    .venv/bin/python -m pip install -q -e '.[dev]' \
    2> >(grep -v "^WARNING: Location '.*' is ignored: it is neither a file nor a directory\.$" >&2)
  rm -f .venv/.stamp-*
  touch "$stamp"
fi
cmd=${1:-demo}
shift || true
case "$cmd" in
  demo)  exec .venv/bin/standstill demo "$@" ;;
  test)
    .venv/bin/ruff check .
    .venv/bin/mypy
    exec .venv/bin/python -m pytest "$@" ;;
  bench) exec .venv/bin/python -m bench.paper "$@" ;;
  *)     exec .venv/bin/standstill "$cmd" "$@" ;;
esac
