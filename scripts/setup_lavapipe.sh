#!/usr/bin/env bash
# A newer lavapipe (Mesa's CPU Vulkan driver) for Debian 12 machines, whose own Mesa 22.3.6 runs
# paravla's kernels 1.5-2x slower (docs/performance.md, "lavapipe versions"): Mesa
# 25.0.7-2~bpo12+1 from Debian's bookworm-backports archive, checked by sha256, unpacked into
# third_party/lavapipe-25.0.7/ (libvulkan_lvp.so, the libdrm it needs, an ICD manifest naming the
# library relative to itself). Nothing is installed system-wide; scripts/env.sh points the
# Vulkan loader at it (PARAVLA_LAVAPIPE=system keeps the distribution's driver). The EGL/GL
# libraries MuJoCo renders with stay the system's, so frames are unchanged.
#
# Only on Debian 12 x86_64 (the packages' target); elsewhere, or when the archive no longer holds
# these versions, it says so and the system's driver is used. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=${1:-third_party/lavapipe-25.0.7}
POOL=http://deb.debian.org/debian/pool/main
# name, archive path, sha256 (bookworm-backports' Packages index, 2026-12-21)
DEBS=(
  "mesa-vulkan-drivers m/mesa/mesa-vulkan-drivers_25.0.7-2~bpo12+1_amd64.deb 3899f1800424c60a05df5d6913076a526ca8fdbabec43672cd397563d1ca3263"
  "libdrm2 libd/libdrm/libdrm2_2.4.123-1~bpo12+1_amd64.deb 9cc2f341964286295124a32d3625edb76730500625e54a1e682761f883064d7b"
)
if [ -f "$DEST/.complete" ]; then
  exit 0
fi
if [ "$(uname -m)" != x86_64 ] || ! grep -q '^12' /etc/debian_version 2>/dev/null; then
  echo "setup_lavapipe: not Debian 12 x86_64; the system's Vulkan driver is used"
  exit 0
fi
for tool in curl dpkg-deb sha256sum; do
  command -v "$tool" >/dev/null || { echo "setup_lavapipe: $tool is needed" >&2; exit 1; }
done
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for entry in "${DEBS[@]}"; do
  read -r name path sha <<< "$entry"
  deb="$tmp/$(basename "$path")"
  if ! curl -fsSL --retry 3 -o "$deb" "$POOL/${path//\~/%7E}"; then
    echo "setup_lavapipe: $POOL/$path is gone from the archive; the system's Vulkan driver is used" >&2
    exit 0
  fi
  got=$(sha256sum "$deb" | cut -d' ' -f1)
  if [ "$got" != "$sha" ]; then
    echo "setup_lavapipe: $(basename "$deb") has sha256 $got, expected $sha" >&2
    exit 1
  fi
  dpkg-deb -x "$deb" "$tmp/root"
done
mkdir -p "$DEST"
lib="$tmp/root/usr/lib/x86_64-linux-gnu"
cp "$lib/libvulkan_lvp.so" "$DEST/"
cp -L "$lib/libdrm.so.2" "$DEST/"
cp "$tmp/root/usr/share/doc/mesa-vulkan-drivers/copyright" "$DEST/copyright.mesa"
# a library_path with a separator is relative to the manifest (Vulkan loader's manifest rules)
cat > "$DEST/lvp_icd.json" <<'EOF'
{
    "file_format_version": "1.0.0",
    "ICD": {
        "library_path": "./libvulkan_lvp.so",
        "api_version": "1.4.305"
    }
}
EOF
touch "$DEST/.complete"
echo "setup_lavapipe: lavapipe (Mesa 25.0.7) in $DEST"
