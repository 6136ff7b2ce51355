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
