#!/usr/bin/env bash
# Installs PyTorch (CPU use; PyPI's Linux wheel brings its CUDA libraries, ~7 GB), transformers
# 4.57 and lerobot 0.4.4 into third_party/torch-reference: the reference that writes the SmolVLA
# parity fixtures (tests/reference/smolvla_fixture.py). Not part of CI or of the tests: the
# fixtures are committed. lerobot is installed without its dependencies (it pins a robotics
# stack the model code does not import); the versions of what it does import are pinned in
# scripts/torch-reference-requirements.txt (a `pip freeze` of the environment that wrote the
# committed fixtures). Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=third_party/torch-reference
STAMP="$DEST/.installed-$(cat scripts/torch-reference-requirements.txt | sha256sum | cut -c1-16)"
[ -f "$STAMP" ] && exit 0
python3 -m venv "$DEST"
"$DEST/bin/pip" install -q -r scripts/torch-reference-requirements.txt
"$DEST/bin/pip" install -q --no-deps "lerobot==0.4.4"
"$DEST/bin/python" -c "from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy"
touch "$STAMP"
echo "setup_torch_reference: ok ($DEST)"
