#!/usr/bin/env bash
# Test the Blender add-on headless with bpy (Blender as a Python module).
#
# Run from anywhere: `bash plugins/blender/ci.sh`. Idempotent: it installs the
# system libraries bpy loads (only when missing, only as root with apt-get),
# makes the bpy environment .ci-bpy-venv at the repo root when it is missing or
# broken (bpy pins numpy < 2, so it cannot share the main environment), writes
# the test files with mocaptools from the main environment, and runs
# plugins/blender/tests with the bpy environment's python. Exits non-zero when
# anything fails.
set -euo pipefail
cd "$(dirname "$0")/../.."

BPY_VERSION="${MOCAPTOOLS_BPY_VERSION:-5.0.1}"
VENV=.ci-bpy-venv
APT_PACKAGES="libx11-6 libxext6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libsm6 libice6 libgl1 libegl1"

# 1. System libraries that bpy's shared library links against.
if command -v apt-get >/dev/null 2>&1 && command -v dpkg-query >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  missing=""
  for p in $APT_PACKAGES; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
  done
  if [ -n "$missing" ]; then
    echo "blender ci: installing$missing"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null
  fi
fi

# 2. The bpy environment (bpy wheels exist for one Python minor version: 3.11 for bpy 4.x-5.0).
if ! "$VENV/bin/python" -c "import bpy, pytest" >/dev/null 2>&1; then
  py=""
  for candidate in python3.11 /usr/bin/python3.11 python3; do
    if command -v "$candidate" >/dev/null 2>&1 \
        && "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
      py="$candidate"
      break
    fi
  done
  if [ -z "$py" ]; then
    echo "blender ci: bpy $BPY_VERSION needs Python 3.11, none found" >&2
    exit 1
  fi
  echo "blender ci: creating $VENV with $py and bpy $BPY_VERSION"
  rm -rf "$VENV"
  "$py" -m venv "$VENV"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "bpy==$BPY_VERSION" "numpy<2" pytest
fi
"$VENV/bin/python" -c "import bpy; print('blender ci: bpy', bpy.app.version_string)"

# 3. Test files, written with mocaptools by the main environment.
main_py=""
for candidate in "${MOCAPTOOLS_PYTHON:-}" .ci-venv/bin/python .venv/bin/python python python3; do
  if [ -n "$candidate" ] && command -v "$candidate" >/dev/null 2>&1 \
      && "$candidate" -c "import mocaptools.io, mocaptools.layout, mocaptools.sample" >/dev/null 2>&1; then
    main_py="$candidate"
    break
  fi
done
if [ -z "$main_py" ]; then
  echo "blender ci: no python with mocaptools found (set MOCAPTOOLS_PYTHON) to write the test files" >&2
  exit 1
fi
fixtures="$(mktemp -d)"
trap 'rm -rf "$fixtures"' EXIT
"$main_py" plugins/blender/tests/make_fixtures.py "$fixtures" >/dev/null

# 4. The add-on tests.
MOCAPTOOLS_BLENDER_FIXTURES="$fixtures" "$VENV/bin/python" -m pytest plugins/blender/tests -p no:cacheprovider -rs
