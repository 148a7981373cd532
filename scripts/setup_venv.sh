#!/usr/bin/env bash
# Build (or update) a virtual environment with modattn, its LeRobot plugin and the test tools.
#
#   scripts/setup_venv.sh VENV [CONSTRAINTS]
#
# With CONSTRAINTS (a pip constraints file such as requirements/lock-lerobot-0.6.1.txt) every
# package is installed at the version it lists; without, pip picks the newest versions that
# pyproject.toml allows (LeRobot included). PYTHON picks the base interpreter (see find_python.sh).
set -euo pipefail
venv=${1:?usage: scripts/setup_venv.sh VENV [CONSTRAINTS]}
constraints=${2:-}
cd "$(dirname "$0")/.."
py=$venv/bin/python
if [ ! -x "$py" ]; then
  base=$(PYTHON="${PYTHON:-}" scripts/find_python.sh)
  echo "creating $venv with $base"
  "$base" -m venv "$venv"
fi
pin=()
[ -n "$constraints" ] && pin=(-c "$constraints")
"$py" -m pip install --quiet --upgrade pip
"$py" -m pip install --quiet "${pin[@]}" -e '.[test]'
"$py" -m pip install --quiet --no-deps -e plugins/lerobot_policy_modattn
# robosuite depends on the GUI build of OpenCV (opencv-python), LeRobot on the headless one; both
# ship the same cv2 module. Keep the headless build only, at the version pip resolved.
if "$py" -m pip show opencv-python >/dev/null 2>&1; then
  headless=$("$py" -m pip show opencv-python-headless | sed -n 's/^Version: //p')
  "$py" -m pip uninstall --quiet -y opencv-python
  "$py" -m pip install --quiet --force-reinstall --no-deps "opencv-python-headless==$headless"
fi
"$py" -c "import cv2, mujoco, robosuite, pinocchio, lerobot, modattn_data, modattn_train, lerobot_policy_modattn; print('environment ready in $venv:', 'lerobot', lerobot.__version__, 'robosuite', robosuite.__version__, 'mujoco', mujoco.__version__)"
