#!/usr/bin/env bash
# Print the path of a working Python 3.12: `python3.12` on PATH (Ubuntu 24.04), else pyenv's.
set -u
if out=$(python3.12 -c 'import sys; print(sys.executable)' 2>/dev/null); then echo "$out"; exit 0; fi
if command -v pyenv >/dev/null 2>&1; then
  for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.[0-9]+)?$' | sort -t. -k3 -n -r); do
    if out=$(PYENV_VERSION="$v" python3.12 -c 'import sys; print(sys.executable)' 2>/dev/null); then
      echo "$out"; exit 0
    fi
  done
fi
for p in "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12; do
  [ -x "$p" ] && "$p" -c '' 2>/dev/null && { echo "$p"; exit 0; }
done
echo "error: Python 3.12 (ROS 2 Jazzy's Python) was not found. Install it (Ubuntu 24.04: apt install python3.12 python3.12-venv; or pyenv install 3.12) and rerun." >&2
exit 1
