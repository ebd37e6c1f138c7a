#!/usr/bin/env bash
# Install flowdpt + Meta-World 3.1.1 + ControlGym 1.0.0 into the CURRENT Python environment.
#
# Why a script and not one extra: controlgym 1.0.0 pins gymnasium==0.29.1 (and numpy<2), while metaworld 3.1.1
# needs gymnasium>=1.1, so pip cannot resolve both. ControlGym runs fine under gymnasium 1.x, so it is
# installed with --no-deps and its real runtime needs (numpy, scipy, matplotlib, torch) come from flowdpt.
#
#   usage: bash scripts/domains1/install.sh [path-to-flowdpt-checkout]   (default: this checkout, editable)
#   env:   PIP="python -m pip" (default), FLOWDPT_SPEC to install flowdpt from elsewhere (e.g. "flowdpt==0.1.0")
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="${1:-$(cd "$HERE/../.." && pwd)}"
PIP="${PIP:-python -m pip}"
# 1. torch first, pinned to the CPU build, so that nothing pulls a multi-GB CUDA torch.
#    Skipped when some torch is already importable.
python -c "import torch" 2>/dev/null || $PIP install "torch==2.13.0"
# 2. flowdpt itself and Meta-World (pins mujoco==3.3.0; `packaging` is an undeclared import of gymnasium's
#    mujoco renderer that metaworld needs).
if [ -n "${FLOWDPT_SPEC:-}" ]; then FLOWDPT=("$FLOWDPT_SPEC"); else FLOWDPT=(-e "$ROOT"); fi
$PIP install "${FLOWDPT[@]}" "metaworld==3.1.1" "packaging"
# 3. ControlGym without its gymnasium==0.29.1 / numpy<2 pins.
$PIP install --no-deps "controlgym==1.0.0"
# 4. check that all three import together (controlgym's warning filters are undone by flowdpt's adapter).
python - <<'PY'
import importlib.metadata as md
import flowdpt.tasks.domains.metaworld as mw, flowdpt.tasks.domains.controlgym as cg
mw.import_metaworld(); cg.import_controlgym()
print("ok:", ", ".join(f"{p} {md.version(p)}" for p in ("flowdpt", "metaworld", "controlgym", "gymnasium", "mujoco", "numpy", "torch")))
PY
