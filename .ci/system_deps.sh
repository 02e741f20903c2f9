#!/usr/bin/env bash
# Debian packages: GL for headless MuJoCo rendering on the CPU (MUJOCO_GL=egl, Mesa llvmpipe)
# and FFmpeg for video decoding.
set -euo pipefail
# ffmpeg: shared libraries torchcodec loads to decode LeRobot video datasets.
packages=(libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2 libglx-mesa0 ffmpeg)
missing=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing GL packages for headless MuJoCo: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
