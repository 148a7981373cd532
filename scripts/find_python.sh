#!/usr/bin/env bash
# Print the path of a Python >= 3.12 interpreter, looking on PATH and in pyenv's versions.
# Exit 1 with an explanation when none is found.
set -u
ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; }
candidates=()
[ -n "${PYTHON:-}" ] && candidates+=("$PYTHON")
for v in python3.12 python3.13 python3 python; do
  p=$(command -v "$v" 2>/dev/null) && candidates+=("$p")
done
pyenv_root=${PYENV_ROOT:-$HOME/.pyenv}
if command -v pyenv >/dev/null 2>&1; then pyenv_root=$(pyenv root); fi
for d in $(ls -d "$pyenv_root"/versions/3.1[2-9]* 2>/dev/null | sort -V); do
  for exe in "$d"/bin/python3.1[2-9] "$d"/bin/python3; do [ -x "$exe" ] && candidates+=("$exe"); done
done
for c in "${candidates[@]}"; do
  if ok "$c"; then echo "$c"; exit 0; fi
done
echo "error: modattn needs Python >= 3.12 (lerobot 0.6.1 requires it), and none was found." >&2
echo "  looked at: \$PYTHON, python3.12, python3.13, python3, python on PATH, and $pyenv_root/versions/3.12*+" >&2
echo "  fix: install one (e.g. 'pyenv install 3.12') or run 'make setup PYTHON=/path/to/python3.12'" >&2
exit 1
