#!/usr/bin/env bash
# System packages the project needs. Installs only what is missing, so a second run is instant.
set -euo pipefail

need=()
# libjemalloc2: large-tensor updates (the coming PPO trainer) ran 1.6-2.2x faster with it than with glibc malloc here.
# chromium: the browser the tests open `transfer report`'s page in (headless), as a reader would.
for pkg in libjemalloc2 chromium; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done

if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; else SUDO=; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"
fi

# SAPIEN's Vulkan renderer: a GPU brings its own driver; a CPU needs Mesa lavapipe 24.3+.
if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi >/dev/null 2>&1; then
  bash "$(dirname "$0")/vulkan-deps.sh"
fi
