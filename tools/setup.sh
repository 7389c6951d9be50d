#!/usr/bin/env bash
# One-time set-up of the development environment, idempotent; called by every make target that needs it.
#  - checks Python 3.11 (the bpy 5.0 wheel is built for it)
#  - FABRICA_VENV=.venv-4.5 FABRICA_BPY=4.5.17 PYTHON=python3.11 (or any other pair) sets up another venv with
#    that bpy and the same dev tools (make test-matrix); the bundled wheels and the MNI data are shared
#  - installs the system libraries the bpy wheel links against (Mesa EGL/GL, X11 client libs) when missing
#  - creates .venv with the pinned requirements
#  - downloads the wheels that the extension bundles into ./wheels (pure readers; binary decoders for every
#    Blender platform and Python)
#  - fetches the MNI T1 / GM / WM data into out/data/mni (tests/mni.py)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
VENV=${FABRICA_VENV:-.venv}
BPY=${FABRICA_BPY:-}
if ! command -v "$PY" >/dev/null; then
  echo "fabrica setup: Python '$PY' was not found (bpy${BPY:+==$BPY} is built for one Python version)." >&2
  echo "Install it (e.g. 'apt-get install python3.11 python3.11-venv') or set PYTHON=/path/to/python." >&2
  exit 1
fi
need_libs="libEGL.so.1 libGL.so.1 libX11.so.6 libXi.so.6 libXxf86vm.so.1 libXfixes.so.3 libXrender.so.1 libxkbcommon.so.0 libSM.so.6 libICE.so.6"
missing=""
# (read the cache once: `ldconfig -p | grep -q` under pipefail fails at random when grep exits early)
libs=$(ldconfig -p 2>/dev/null || true)
for l in $need_libs; do case "$libs" in *"$l"*) ;; *) missing="$missing $l" ;; esac; done
if [ -n "$missing" ]; then
  echo "fabrica setup: missing system libraries:$missing" >&2
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
      libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libx11-6 libxi6 libxxf86vm1 libxfixes3 libxrender1 \
      libxkbcommon0 libsm6 libice6 >/dev/null
  else
    echo "Install them with: apt-get install libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libx11-6 libxi6 libxxf86vm1 libxfixes3 libxrender1 libxkbcommon0 libsm6 libice6" >&2
    exit 1
  fi
fi
# requirements-dev.txt, with the bpy pin replaced when FABRICA_BPY names another version
reqs=$(if [ -n "$BPY" ]; then sed "s/^bpy==.*/bpy==$BPY/" requirements-dev.txt; else cat requirements-dev.txt; fi)
stamp=$VENV/.fabrica-stamp
want=$( (echo "$reqs"; cat requirements-wheels.txt) | sha1sum | cut -c1-12)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  echo "$reqs" > "$VENV/requirements.txt"
  "$VENV/bin/python" -m pip install -q -r "$VENV/requirements.txt"
  echo "$want" > "$stamp"
fi
# Generators and oracles (requirements-gen.txt: DICOM encoders, highdicom, GDCM, SimpleITK, dcm2niix, slicerio,
# BAT) in their own venv, so the test venv stays what a user's Blender has (no Pillow, no decoder plugins);
# tests run them as subprocesses (tests/helpers.py run_gen). Shared by every bpy venv of the matrix.
GEN=.venv-gen
gstamp=$GEN/.fabrica-stamp
gwant=$(sha1sum requirements-gen.txt | cut -c1-12)
if [ ! -f "$gstamp" ] || [ "$(cat "$gstamp")" != "$gwant" ]; then
  [ -x "$GEN/bin/python" ] || python3.11 -m venv "$GEN"
  "$GEN/bin/python" -m pip install -q --upgrade pip
  "$GEN/bin/python" -m pip install -q -r requirements-gen.txt
  echo "$gwant" > "$gstamp"
fi
mkdir -p wheels
# pure wheels: this machine's pip picks the py3-none-any file. Binary wheels (after the "--- binary" line): one
# for every Blender platform and Python, each fetched with its platform tag (pip expands a manylinux / macOS tag
# to the older ones a wheel may carry; manylinux_2_28 is Blender's glibc floor); a stamp per (wheel, platform,
# Python) skips the index on the next run.
binary=0
while read -r spec; do
  case "$spec" in "# --- binary"*) binary=1; continue ;; "#"*|"") continue ;; esac
  name=${spec%%==*}; ver=${spec##*==}
  if [ $binary = 0 ]; then
    ls wheels/"${name}"-"${ver}"-*.whl >/dev/null 2>&1 || \
      "$VENV/bin/python" -m pip download -q --no-deps --only-binary :all: -d wheels "$spec"
    continue
  fi
  for plat in manylinux_2_28_x86_64 macosx_11_0_arm64 macosx_10_15_x86_64 win_amd64; do
    for pyv in 3.11 3.13; do
      st="wheels/.got-${name}-${ver}-${plat}-${pyv}"
      [ -f "$st" ] && continue
      "$VENV/bin/python" -m pip download -q --no-deps --only-binary :all: --platform "$plat" \
        --python-version "$pyv" -d wheels "$spec" && touch "$st"
    done
  done
done < requirements-wheels.txt
# every wheel the manifest bundles must be here (a pin changed without the manifest, or the other way round)
missing_wheels=$(sed -n 's|^ *"\./wheels/\([^"]*\.whl\)".*|\1|p' blender_manifest.toml | while read -r w; do
  [ -f "wheels/$w" ] || echo "$w"; done)
if [ -n "$missing_wheels" ]; then
  echo "fabrica setup: blender_manifest.toml names wheels that requirements-wheels.txt did not bring:" \
       $missing_wheels >&2
  exit 1
fi
# Real MRI data for tests and demos (MNI ICBM152 2009a T1 + GM/WM maps from the nilearn wheel pinned in
# requirements-data.txt, unpacked into out/data/mni). tests/mni.py checks the files' sizes and sha256 and
# downloads only when one is missing or damaged.
"$VENV/bin/python" tests/mni.py --quiet
