#!/usr/bin/env bash
# Builds .venv-openpi: openpi's own websocket client and server packages from PyPI, in an environment of their own
# (they pin numpy<2, tlcbench's venv has numpy 2). tests/integration/bench/test_remote_openpi.py serves a small policy with the
# real `openpi-server` from it and evaluates it with `tlcbench run --policy openpi`.
# Idempotent and offline once built: an environment whose stamp matches the pins below is reused as it is.
# Usage: scripts/openpi_env.sh [ENV_DIR]   (default: .venv-openpi; uv from .venv/bin/uv, or $UV)
set -euo pipefail
cd "$(dirname "$0")/.."
ENV_DIR=${1:-.venv-openpi}
UV=${UV:-.venv/bin/uv}
# Everything that resolves from PyPI for openpi-server 0.1.0 + openpi-client 0.1.2, pinned (checked 2026-12-18).
# typing_extensions: openpi_client.websocket_client_policy imports it without declaring it.
# pillow: tlcbench's own (lerobot caps it below 13), so the two resize alike: Pillow 13.0's bilinear differs from
# 12.3's by 1 in some pixels for some sizes (e.g. 300x97 to 224), and the tests compare openpi's resize with ours.
PINS=(
  openpi-server==0.1.0 openpi-client==0.1.2 numpy==1.26.4 typing-extensions==4.16.0
  absl-py==2.5.1 attrs==26.1.0 dm-tree==0.1.10 msgpack==1.2.4 pillow==12.3.0 websockets==17.4 wrapt==2.5.2
)
STAMP="$ENV_DIR/.tlcbench-openpi-pins"
if [ -x "$ENV_DIR/bin/python" ] && [ "$(cat "$STAMP" 2>/dev/null)" = "${PINS[*]}" ]; then
  exit 0
fi
# numpy 1.26.4 ships wheels up to Python 3.12: take the first 3.10-3.12 interpreter that really runs, the one
# tlcbench's venv was made from first.
python=""
ok() { "$1" -c 'import sys; sys.exit(0 if (3, 10) <= sys.version_info[:2] <= (3, 12) else 1)' >/dev/null 2>&1; }
if [ -x .venv/bin/python ]; then
  base=$(.venv/bin/python -c 'import sys; print(sys._base_executable)')
  ok "$base" && python=$base
fi
if [ -z "$python" ] && ! python=$(scripts/find_python.sh 3.10 3.12); then
  echo "error: $ENV_DIR needs Python 3.10-3.12 (numpy 1.26.4, which openpi-client needs, has no wheel for newer)" >&2
  exit 1
fi
[ -x "$UV" ] || { echo "error: $UV not found: run make setup first (or set UV)" >&2; exit 1; }
rm -rf "$ENV_DIR"
"$UV" venv -q --python "$python" "$ENV_DIR"
VIRTUAL_ENV="$ENV_DIR" "$UV" pip install -q --python "$ENV_DIR/bin/python" "${PINS[@]}"
"$ENV_DIR/bin/python" -c 'import openpi_server, openpi_client.websocket_client_policy'
echo "${PINS[*]}" > "$STAMP"
echo "built $ENV_DIR: openpi-server 0.1.0, openpi-client 0.1.2 (Python $("$ENV_DIR/bin/python" -c 'import platform; print(platform.python_version())'))"
