# Sourced by the scripts: environment for running paravla headless.
# wgpu/Vulkan loaders print warnings without a runtime dir; give them a private one.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
  export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/paravla-xdg-$(id -u)"
  mkdir -p -m 700 "$XDG_RUNTIME_DIR"
fi
export PATH="$HOME/.cargo/bin:$PATH"
# LIBERO meshes and textures: an existing copy (CI: ../shared), else the fetched one.
if [ -z "${PARAVLA_LIBERO_ASSETS:-}" ]; then
  if [ -d ../shared/libero/scene/assets ]; then
    export PARAVLA_LIBERO_ASSETS="$(cd ../shared/libero/scene/assets && pwd)"
  else
    export PARAVLA_LIBERO_ASSETS="$PWD/third_party/libero-assets"
  fi
fi
# lavapipe from scripts/setup_lavapipe.sh (Debian 12: Mesa 25 instead of the system's 22.3), in
# place of the system's lavapipe and beside every other Vulkan driver; not when the caller chose
# drivers (VK_DRIVER_FILES / VK_ICD_FILENAMES) or asked for the system's (PARAVLA_LAVAPIPE=system).
if [ "${PARAVLA_LAVAPIPE:-}" != system ] && [ -z "${VK_DRIVER_FILES:-}${VK_ICD_FILENAMES:-}" ] \
  && [ -f "$PWD/third_party/lavapipe-25.0.7/.complete" ]; then
  VK_DRIVER_FILES="$PWD/third_party/lavapipe-25.0.7/lvp_icd.json"
  for f in /usr/share/vulkan/icd.d/*.json /usr/local/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json; do
    case "$(basename "$f")" in lvp_icd*) ;; *) [ -e "$f" ] && VK_DRIVER_FILES="$VK_DRIVER_FILES:$f" ;; esac
  done
  export VK_DRIVER_FILES VK_ICD_FILENAMES="$VK_DRIVER_FILES"
  export LD_LIBRARY_PATH="$PWD/third_party/lavapipe-25.0.7${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
