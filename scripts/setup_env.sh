#!/usr/bin/env bash
# Create (or reuse) .venv with the pinned dependencies and every package of ros2_ws/src installed in
# development mode.  Sourced by scripts/main.sh and scripts/test.sh; safe to run repeatedly.
_needle_setup() {
local ROOT VENV PY STAMP WANT pkg src
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV with $($PY --version)"
  "$PY" -m venv "$VENV" || return 1
fi
STAMP="$VENV/.needle_stamp"
WANT="$(cat "$ROOT/requirements.txt" "$ROOT/constraints.txt" "$ROOT"/ros2_ws/src/*/setup.py | sha256sum | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
  echo "[setup] installing pinned dependencies into $VENV"
  "$VENV/bin/python" -m pip install --quiet -r "$ROOT/requirements.txt" -c "$ROOT/constraints.txt" || return 1
  for src in "$ROOT"/ros2_ws/src/*/; do
    [ -f "$src/package.xml" ] || continue
    "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e "$src" || return 1
  done
  echo "$WANT" > "$STAMP"
  # A package that moved or was renamed (issue 24 split needle_robot_sim and needle_bringup)
  # leaves its development install behind: drop egg-links, .pth lines, egg-info and ament
  # markers of needle packages no longer in ros2_ws/src.
  for link in "$VENV"/lib/python3*/site-packages/needle*.egg-link; do
    [ -f "$link" ] || continue
    src="$(head -n 1 "$link")"
    if [ ! -f "$src/package.xml" ] || [ ! -d "$src/$(basename "$src")" ] \
        || [ "$(basename "$link" .egg-link | tr - _)" != "$(basename "$src")" ]; then
      rm -f "$link"
      [ -f "$src/package.xml" ] || sed -i "\|^$src\$|d" "$(dirname "$link")/easy-install.pth"
    fi
  done
  for src in "$ROOT"/ros2_ws/src/*/; do
    for info in "$src"*.egg-info; do
      [ -d "$info" ] && [ "$(basename "$info")" != "$(basename "$src").egg-info" ] && rm -rf "$info"
    done
  done
  for marker in "$VENV"/share/ament_index/resource_index/packages/needle_*; do
    [ -e "$marker" ] || continue
    pkg="$(basename "$marker")"
    [ -f "$ROOT/ros2_ws/src/$pkg/package.xml" ] || rm -rf "$marker" "$VENV/share/$pkg"
  done
fi
# The ament index of the development install, as colcon build --symlink-install lays it out:
# a resource marker per package and share/<pkg>/ linking package.xml and config/ to the source,
# so ament_index_python finds the packages and their scenario files under AMENT_PREFIX_PATH.
for src in "$ROOT"/ros2_ws/src/*/; do
  pkg="$(basename "$src")"
  [ -f "$src/package.xml" ] || continue
  mkdir -p "$VENV/share/ament_index/resource_index/packages" "$VENV/share/$pkg"
  : > "$VENV/share/ament_index/resource_index/packages/$pkg"
  ln -sfn "${src%/}/package.xml" "$VENV/share/$pkg/package.xml"
  if [ -d "$src/config" ]; then ln -sfn "${src%/}/config" "$VENV/share/$pkg/config"; fi
done
export VIRTUAL_ENV="$VENV"
export PATH="$VENV/bin:$PATH"
export AMENT_PREFIX_PATH="$VENV"
export PYTHONUNBUFFERED=1
}
# A function, so that sourcing this file does not change the caller's shell options.
_needle_setup || { echo "[setup] failed" >&2; return 1 2>/dev/null || exit 1; }
unset -f _needle_setup
