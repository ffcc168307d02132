#!/usr/bin/env bash
# Set up a fresh machine for dynagrasp: system packages (ffmpeg, EGL), a Python 3.12 venv in .venv, the project.
# Idempotent: a second run only checks. Used by `make setup` (and so by `make demo` and `make test`).
set -euo pipefail
cd "$(dirname "$0")/.."

# ---- system packages (Debian): ffmpeg for torchcodec/video, EGL + Mesa for headless MuJoCo rendering
need=()
for pkg in ffmpeg libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if ((${#need[@]})); then
  echo "setup: installing system packages: ${need[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

# ---- Python 3.12
find_python() {
  local c
  for c in python3.12 "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
      command -v "$c"; return 0
    fi
  done
  return 1
}
if [ ! -x .venv/bin/python ]; then
  PY=$(find_python) || {
    echo "setup: no python3.12 found; install it (Debian 13: apt-get install python3.12 python3.12-venv; or pyenv install 3.12)" >&2
    exit 1
  }
  echo "setup: creating .venv with $PY"
  "$PY" -m venv .venv
fi

# ---- the project and its LeRobot env plugin (re-installed when either pyproject.toml changes)
stamp=.venv/.dynagrasp-installed
want=$(cat pyproject.toml plugins/lerobot_env_dynagrasp/pyproject.toml | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing the project into .venv (first time: a few minutes, torch is large)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[dev]"
  # lerobot_env_dynagrasp: --env.type=dynagrasp for lerobot-eval / lerobot-train (found by lerobot itself)
  .venv/bin/python -m pip install -q -e plugins/lerobot_env_dynagrasp
  echo "$want" > "$stamp"
fi
echo "setup: ready (.venv, MUJOCO_GL=egl)"
