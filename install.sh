#!/usr/bin/env bash
# Creates .venv (Python 3.12 when the machine has it, else 3.11) and installs omega_jax with every
# extra, pinned by constraints.txt. Usage: ./install.sh [VENV_DIR]
set -euo pipefail
cd "$(dirname "$0")"
venv=${1:-.venv}
python=""
for candidate in python3.12 "$(ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12*/bin/python3.12 2>/dev/null | tail -n 1)" python3.11 python3; do
  if [ -n "$candidate" ] && "$candidate" -c 'import sys; assert sys.version_info >= (3, 11)' 2>/dev/null; then
    python=$candidate
    break
  fi
done
if [ -z "$python" ]; then
  echo "install.sh: no Python >= 3.11 found (tried python3.12, pyenv 3.12, python3.11, python3)" >&2
  exit 1
fi
echo "install.sh: using $("$python" -V) at $(command -v "$python" || echo "$python")"
"$python" -m venv "$venv"
"$venv/bin/python" -m pip install -q --upgrade pip
"$venv/bin/python" -m pip install -q -c constraints.txt -e ".[all]"
echo "install.sh: installed into $venv"
