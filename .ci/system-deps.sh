#!/usr/bin/env bash
# Installs the Debian runtime libraries that the open3d and gmsh wheels link, if any is missing.
set -euo pipefail
pkgs=(libusb-1.0-0 libglu1-mesa libgl1 libglx0 libopengl0 libegl1 libxrender1 libxcursor1 libxfixes3
      libxext6 libxft2 libfontconfig1 libxinerama1 libx11-6 libgomp1 libudev1)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then exit 0; fi
echo "installing system libraries: ${missing[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
