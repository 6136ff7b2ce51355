#!/usr/bin/env bash
# Installs the Python reference implementations' packages (JAX on the CPU, numpy) into
# third_party/reference-python, pinned by sha256 (scripts/reference-requirements.txt). Only
# tests use them; nothing in paravla runs Python. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=third_party/reference-python
STAMP="$DEST/.installed-$(sha256sum scripts/reference-requirements.txt | cut -c1-16)"
[ -f "$STAMP" ] && exit 0
command -v python3 >/dev/null || { echo "setup_reference: python3 is needed" >&2; exit 1; }
ver=$(python3 -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
if [ "$ver" != "3.11" ]; then
  echo "setup_reference: the pinned wheels are for CPython 3.11, this is $ver (edit scripts/reference-requirements.txt)" >&2
  exit 1
fi
rm -rf "$DEST"
python3 -m pip install -q --no-deps --only-binary=:all: --require-hashes --target "$DEST" \
  -r scripts/reference-requirements.txt
touch "$STAMP"
echo "setup_reference: ok ($DEST)"
