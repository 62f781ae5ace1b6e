#!/usr/bin/env bash
# Vulkan for SAPIEN 3 on a CPU: Mesa's lavapipe 24.3 or newer (SAPIEN needs
# VK_KHR_external_semaphore_fd). Debian 12 ships Mesa 22.3; its backports suite has Mesa 25.
# The backports suite is derived from the Debian source already configured here (same URIs,
# same keyring), so no registry host is written anywhere. Skips everything when a recent
# enough mesa-vulkan-drivers is already installed.
set -euo pipefail

installed=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
if [ -n "$installed" ] && dpkg --compare-versions "$installed" ge 24.3; then
  exit 0
fi

. /etc/os-release
codename=${VERSION_CODENAME:?no VERSION_CODENAME in /etc/os-release}
backports="${codename}-backports"
target=/etc/apt/sources.list.d/transfer-backports.sources
if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; else SUDO=; fi

if [ ! -f "$target" ]; then
  uri= keyring=
  if [ -f /etc/apt/sources.list.d/debian.sources ]; then
    # deb822: the stanza whose Suites list the release itself.
    stanza=$(awk -v s="$codename" 'BEGIN{RS=""} $0 ~ "Suites:[^\n]*(^| )"s"( |$|\n)" {print; exit}' /etc/apt/sources.list.d/debian.sources)
    uri=$(printf '%s\n' "$stanza" | awk '/^URIs:/{print $2; exit}')
    keyring=$(printf '%s\n' "$stanza" | awk '/^Signed-By:/{print $2; exit}')
  fi
  if [ -z "$uri" ] && [ -f /etc/apt/sources.list ]; then
    uri=$(awk -v s="$codename" '$1=="deb" && $3==s {print $2; exit}' /etc/apt/sources.list)
  fi
  if [ -z "$uri" ]; then
    echo "error: no Debian source for '$codename' found in /etc/apt; add ${backports} by hand, then install mesa-vulkan-drivers and libvulkan1 from it" >&2
    exit 2
  fi
  {
    echo "Types: deb"
    echo "URIs: $uri"
    echo "Suites: $backports"
    echo "Components: main"
    [ -n "$keyring" ] && echo "Signed-By: $keyring"
  } | $SUDO tee "$target.tmp" >/dev/null
  $SUDO mv "$target.tmp" "$target"
fi

$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t "$backports" mesa-vulkan-drivers libvulkan1
