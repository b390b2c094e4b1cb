#!/usr/bin/env bash
# One-time set-up, run by `make` before anything else: the Debian packages crowd needs (when
# missing), then a virtual environment in .venv with crowd installed (editable) and its extras.
# Safe to run again: it only does what is not done yet.
set -euo pipefail
cd "$(dirname "$0")/.."

# Headless OpenGL 4.3 comes from Mesa's EGL (llvmpipe without a GPU); xvfb gives windows a
# display where there is none; xauth lets xvfb-run start it.
debs=(libegl1 libegl-mesa0 libgl1-mesa-dri xvfb xauth)
missing=()
for p in "${debs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  if [ "$(id -u)" -eq 0 ]; then sudo=""; else sudo="sudo"; fi
  log=$(mktemp)
  if ! { $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y \
         -qq --no-install-recommends "${missing[@]}"; } >"$log" 2>&1; then
    cat "$log" >&2
    echo "setup: could not install ${missing[*]}" >&2
    exit 1
  fi
  rm -f "$log"
fi

py=${PYTHON:-python3}
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "setup: crowd needs Python 3.11 or newer; $py is $("$py" --version 2>&1)" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$py" -m venv .venv
fi
stamp=.venv/.crowd-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing crowd and its test extras into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[test,window,plot]"
  touch "$stamp"
fi

# The Khronos glTF-Validator checks the .glb files we write (tests skip without it). Node is
# optional: a machine without it, or without the npm registry, just skips those tests.
validator=.venv/node/node_modules/gltf-validator
if [ ! -d "$validator" ] && command -v npm >/dev/null 2>&1; then
  echo "setup: installing the glTF-Validator (npm gltf-validator) into .venv/node"
  npm install --silent --no-audit --no-fund --prefix .venv/node gltf-validator@2.0.0-dev.3.10 \
    >/dev/null 2>&1 || echo "setup: could not install gltf-validator; its tests will skip"
fi
