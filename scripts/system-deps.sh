#!/usr/bin/env bash
# System packages the project needs. Installs only what is missing, so a second run is instant.
set -euo pipefail

need=()
# libjemalloc2: the PPO update runs 1.6-2.2x faster with jemalloc than glibc malloc here.
for pkg in libjemalloc2; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done

if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; else SUDO=; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"
fi
