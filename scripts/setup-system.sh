#!/usr/bin/env bash
# Debian packages the tests and the demo need, installed only when missing.
#   chromium            - the real browser the stage tests drive (Playwright, executable_path)
#   libegl1 libegl-mesa0 libgl1-mesa-dri - EGL/llvmpipe for the offline renderer (moderngl)
#   libopenni2-0        - the real OpenNI2 library the openni2 capture source is tested against
#   libgl1 libglib2.0-0 - what OpenCV (the webcam source, from MediaPipe's opencv-contrib-python) loads
# Needs root (or sudo) and apt; elsewhere it says what to install and carries on.
set -u
need=()
[ -x /usr/bin/chromium ] || need+=(chromium)
ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || need+=(libegl1 libegl-mesa0)
[ -e /usr/lib/x86_64-linux-gnu/dri ] || [ -e /usr/lib/aarch64-linux-gnu/dri ] || need+=(libgl1-mesa-dri)
ldconfig -p 2>/dev/null | grep -q 'libOpenNI2' || need+=(libopenni2-0)
ldconfig -p 2>/dev/null | grep -q 'libGL.so.1' || need+=(libgl1)
ldconfig -p 2>/dev/null | grep -q 'libglib-2.0.so.0' || need+=(libglib2.0-0)
[ ${#need[@]} -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null 2>&1; then
  echo "setup: please install these system packages: ${need[*]}" >&2
  exit 0
fi
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
echo "setup: installing ${need[*]}" >&2
$SUDO apt-get update -qq >/dev/null 2>&1 || true
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null \
  || echo "setup: could not install ${need[*]}; tests that need them will say so" >&2
