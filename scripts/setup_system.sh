#!/usr/bin/env bash
# System packages that unidex-bench needs on Debian bookworm (run as root or with sudo available).
# - libvulkan1 + a Vulkan driver: SAPIEN's renderer needs a Vulkan device with VK_KHR_external_semaphore_fd.
#   Without a GPU driver that means Mesa lavapipe >= 24.3, which bookworm has only in bookworm-backports
#   (bookworm's own Mesa 22.3 fails with "failed to find a rendering device").
# - libusb-1.0-0: open3d's wheel links against it.
# - chromium: the leaderboard page's test opens it headless.
# - g++: torch.compile's CPU backend (inductor) builds its kernels with it (`evaluate --compile`).
# Idempotent: installs nothing when everything is already present.
set -euo pipefail

SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi

have_pkg() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }
pkg_version() { dpkg-query -W -f='${Version}' "$1" 2>/dev/null || true; }

gpu_vulkan_icd() {
  # An NVIDIA (or other vendor) Vulkan ICD means lavapipe is not needed.
  ls /usr/share/vulkan/icd.d/nvidia_icd*.json /etc/vulkan/icd.d/nvidia_icd*.json \
     /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd*.json 2>/dev/null | head -n 1
}

mesa_ok() {
  have_pkg mesa-vulkan-drivers || return 1
  dpkg --compare-versions "$(pkg_version mesa-vulkan-drivers)" ge 24.3
}

need_update=1
apt_update_once() {
  if [ "$need_update" = 1 ]; then $SUDO apt-get update -qq; need_update=0; fi
}

missing=()
for p in libvulkan1 libusb-1.0-0 chromium g++; do have_pkg "$p" || missing+=("$p"); done

if [ -z "$(gpu_vulkan_icd)" ] && ! mesa_ok; then
  if ! command -v apt-get >/dev/null; then
    echo "setup: no GPU Vulkan driver and no apt-get: install Mesa lavapipe >= 24.3 (mesa-vulkan-drivers) by hand" >&2
    exit 1
  fi
  codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
  if [ "$codename" = "bookworm" ]; then
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "setup: adding bookworm-backports for Mesa lavapipe >= 24.3"
      printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
        | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.sources >/dev/null
      need_update=1
    fi
    apt_update_once
    echo "setup: installing mesa-vulkan-drivers and libvulkan1 from bookworm-backports"
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1
  else
    apt_update_once
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1
    mesa_ok || { echo "setup: Mesa $(pkg_version mesa-vulkan-drivers) < 24.3: SAPIEN cannot render on the CPU" >&2; exit 1; }
  fi
fi

if [ "${#missing[@]}" -gt 0 ]; then
  missing_now=()
  for p in "${missing[@]}"; do have_pkg "$p" || missing_now+=("$p"); done
  if [ "${#missing_now[@]}" -gt 0 ]; then
    apt_update_once
    echo "setup: installing ${missing_now[*]}"
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing_now[@]}"
  fi
fi
