#!/usr/bin/env bash
# make test-matrix: the whole suite against the built zip on both ends of the supported range, each end in its own
# venv set up by tools/setup.sh (FABRICA_VENV / FABRICA_BPY / PYTHON; the download is skipped while the venv's stamp
# matches). Usage: tools/test_matrix.sh ZIP BPY_VERSION:PYTHON:VENV ...
#   PYTHON is a command or a version ("3.13"): python3.13 on PATH, else pyenv's ~/.pyenv/versions/3.13*/.
set -uo pipefail
cd "$(dirname "$0")/.."
zip=$1
shift
runs() { "$1" -c 'import sys' >/dev/null 2>&1; }  # a pyenv shim exists on PATH even when its version is not active
find_python() {
  local want=$1 p
  case "$want" in
    */*|python*) p=$(command -v "$want") && runs "$p" && { echo "$p"; return 0; } ;;
  esac
  p=$(command -v "python$want" 2>/dev/null) && runs "$p" && { echo "$p"; return 0; }
  for p in "${PYENV_ROOT:-$HOME/.pyenv}"/versions/"$want"*/bin/python"$want"; do
    [ -x "$p" ] && runs "$p" && { echo "$p"; return 0; }
  done
  return 1
}
status=0
summary=()
for spec in "$@"; do
  IFS=: read -r bpy pyspec venv <<<"$spec"
  if ! py=$(find_python "$pyspec"); then
    echo "test-matrix: bpy $bpy needs Python $pyspec, which was not found (neither python$pyspec on PATH nor" \
         "in ~/.pyenv/versions): install it or put it on PATH" >&2
    summary+=("bpy $bpy: NOT RUN (no Python $pyspec)")
    status=1
    continue
  fi
  echo "== test-matrix: bpy $bpy ($py, $venv)"
  if ! FABRICA_VENV=$venv FABRICA_BPY=$bpy PYTHON=$py bash tools/setup.sh; then
    summary+=("bpy $bpy: set-up FAILED")
    status=1
    continue
  fi
  got=$("$venv/bin/python" -c 'import bpy; print(bpy.app.version_string)' 2>/dev/null | tail -n1)
  t0=$(date +%s)
  FABRICA_ZIP=$zip "$venv/bin/python" -m pytest -c tests/pytest.ini -q tests ${PYTEST_ARGS:-}
  rc=$?
  summary+=("bpy $got: $([ $rc = 0 ] && echo passed || echo "FAILED (pytest exit $rc)") in $(( $(date +%s) - t0 )) s")
  [ $rc = 0 ] || status=1
done
echo "== test-matrix summary"
printf '  %s\n' "${summary[@]}"
exit $status
