#!/usr/bin/env bash
# Installs the one system dependency SAPIEN needs: a Vulkan driver it accepts.
# Debian 12's own Mesa 22.3 lavapipe lacks descriptorBindingPartiallyBound and is
# rejected; Mesa 25 from bookworm-backports works (CPU rendering, no GPU needed).
# Idempotent: returns at once when the driver is already there.
set -euo pipefail
icd=/usr/share/vulkan/icd.d/lvp_icd.json
have_backports_mesa() {
  dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | grep -q 'bpo' && [ -f "$icd" ]
}
if have_backports_mesa; then exit 0; fi
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
list=/etc/apt/sources.list.d/bookworm-backports.list
if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
  echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee "$list" >/dev/null
fi
echo "[setup] installing mesa-vulkan-drivers from bookworm-backports (one time)"
$SUDO apt-get update -qq -o Dir::Etc::sourcelist="$list" -o Dir::Etc::sourceparts=- -o APT::Get::List-Cleanup=0 \
  || $SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
have_backports_mesa || { echo "[setup] error: backports mesa-vulkan-drivers did not install" >&2; exit 1; }
