#!/usr/bin/env bash
# Creates .venv (once) and installs taichi_apic with its test extras into it.
# Re-installs only when pyproject.toml changed.  Usage: source-free; called by the other scripts.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=".venv/.taichi_apic-installed"
want="$(cat pyproject.toml | sha1sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[test]"
  echo "$want" > "$stamp"
fi
# Byte-compile the package, its tests and tools (only what changed since the last time): with
# PYTHONDONTWRITEBYTECODE set, as in many containers and CI images, Python never writes these
# itself, and every process (each run, each test subprocess) compiled the package's sources again
# (0.22 s of imports on the run path, against 0.05 s with bytecode).  Python reads them whether or not it may write them.
.venv/bin/python -m compileall -q taichi_apic tests tools > /dev/null
