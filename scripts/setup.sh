#!/usr/bin/env bash
# Set up a virtual environment for po4ao in .venv (or $VENV).
#
# torch is installed first, on its own, so that pip never resolves a bare "torch"
# requirement to a multi-GB CUDA build on a CPU-only machine:
#   TORCH_SPEC   torch requirement (default torch==2.13.0: the CPU wheel on this
#                project's machines; GPU users: the CUDA build of their choice, or
#                TORCH_SPEC=skip to keep the torch already in the environment)
#   PO4AO_EXTRAS optional extras to install (default "test"; e.g. "test,onnx,oopao"); with
#                "browser" (the live monitor's browser test) Debian's chromium and
#                chromium-driver are installed too when missing (apt-get, as root)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
PO4AO_EXTRAS=${PO4AO_EXTRAS:-test}
PY=${PYTHON:-python3}
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
if [ "$TORCH_SPEC" != "skip" ] && ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  "$VENV/bin/pip" install -q "$TORCH_SPEC"
fi
"$VENV/bin/pip" install -q -e ".[${PO4AO_EXTRAS}]"
case ",${PO4AO_EXTRAS}," in
  *,browser,*)
    if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then
      :
    elif [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      echo "installing chromium and chromium-driver (the monitor's browser test)"
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver
    else
      echo "setup.sh: the 'browser' extra needs Chromium and its driver; install them as root:" >&2
      echo "  apt-get install -y chromium chromium-driver   (Debian/Ubuntu)" >&2
      echo "  (tests/test_monitor_browser.py is skipped without them, and fails under CI)" >&2
    fi
    ;;
esac
"$VENV/bin/python" -c "import torch, po4ao; print('po4ao ready: torch', torch.__version__, '| CUDA available:', torch.cuda.is_available())"
