#!/usr/bin/env bash
# Fetches libmujoco 3.17.0 from the PyPI wheel `mujoco==3.17.0` (the native library only; no
# Python is used at run time) into third_party/mujoco-3.17.0/{lib,include}, with the
# `libmujoco.so` link name mujoco-rs looks for. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=third_party/mujoco-3.17.0
SHA256=23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad  # libmujoco.so.3.17.0 of the manylinux_2_28 wheel
if [ -f "$DEST/lib/libmujoco.so.3.17.0" ] && [ -L "$DEST/lib/libmujoco.so" ]; then
  exit 0
fi
command -v python3 >/dev/null || { echo "setup_mujoco: python3 (with pip) is needed to download the wheel" >&2; exit 1; }
python3 -m pip --version >/dev/null 2>&1 || {
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-pip
}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --platform manylinux_2_28_x86_64 \
  --python-version 3.11 --implementation cp -d "$tmp" mujoco==3.17.0
whl=$(ls "$tmp"/mujoco-3.17.0-*.whl)
mkdir -p "$DEST/lib" "$DEST/include"
python3 - "$whl" "$DEST" <<'PY'
import sys, zipfile, shutil, os
whl, dest = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(whl) as z:
    for n in z.namelist():
        if n == "mujoco/libmujoco.so.3.17.0":
            with z.open(n) as s, open(os.path.join(dest, "lib", "libmujoco.so.3.17.0"), "wb") as d:
                shutil.copyfileobj(s, d)
        elif n.startswith("mujoco/include/mujoco/") and n.endswith(".h"):
            os.makedirs(os.path.join(dest, "include", "mujoco"), exist_ok=True)
            with z.open(n) as s, open(os.path.join(dest, "include", "mujoco", os.path.basename(n)), "wb") as d:
                shutil.copyfileobj(s, d)
PY
ln -sf libmujoco.so.3.17.0 "$DEST/lib/libmujoco.so"
got=$(sha256sum "$DEST/lib/libmujoco.so.3.17.0" | cut -d' ' -f1)
if [ "$got" != "$SHA256" ]; then
  rm -rf "$DEST"
  echo "setup_mujoco: libmujoco.so.3.17.0 has sha256 $got, expected $SHA256" >&2
  exit 1
fi
echo "setup_mujoco: libmujoco 3.17.0 in $DEST/lib"
