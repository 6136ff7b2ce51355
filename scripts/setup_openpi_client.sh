#!/usr/bin/env bash
# Installs openpi's client package from PyPI into a small venv (third_party/openpi-client-venv),
# pinned by sha256 (scripts/openpi-client-requirements.txt), for the serving tests. Nothing in
# paravla runs Python. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=third_party/openpi-client-venv
STAMP="$DEST/.installed-$(sha256sum scripts/openpi-client-requirements.txt | cut -c1-16)"
[ -f "$STAMP" ] && exit 0
command -v python3 >/dev/null || { echo "setup_openpi_client: python3 is needed" >&2; exit 1; }
ver=$(python3 -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
if [ "$ver" != "3.11" ]; then
  echo "setup_openpi_client: the pinned wheels are for CPython 3.11, this is $ver (edit scripts/openpi-client-requirements.txt)" >&2
  exit 1
fi
rm -rf "$DEST"
python3 -m venv --without-pip "$DEST"
# the venv has no pip of its own: the host's pip installs into its site-packages
python3 -m pip install -q --no-deps --only-binary=:all: --require-hashes \
  --target "$("$DEST/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
  -r scripts/openpi-client-requirements.txt
"$DEST/bin/python" -c 'import openpi_client.websocket_client_policy, openpi_client.image_tools'
touch "$STAMP"
echo "setup_openpi_client: ok ($DEST)"
