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
# Another install (unattended-upgrades, a second `make setup`) may hold apt's lock: wait for it, up to
# LOCK_WAIT seconds, instead of failing at once with apt's "Could not get lock".
LOCK_WAIT=${SCVLA_APT_LOCK_WAIT:-600}
apt_lock_holder() {  # pid holding apt's or dpkg's lock, from /proc/locks (readable without root); empty if none
  local f ino pid
  for f in /var/lib/dpkg/lock-frontend /var/lib/dpkg/lock /var/lib/apt/lists/lock; do
    ino=$(stat -c %i "$f" 2>/dev/null) || continue
    pid=$(awk -v ino="$ino" '$2 != "->" { n = split($6, a, ":"); if (a[n] == ino) { print $5; exit } }' /proc/locks)
    if [ -n "$pid" ]; then echo "$pid"; return 0; fi
  done
}
apt_get() {
  local holder
  holder=$(apt_lock_holder)
  if [ -n "$holder" ]; then
    echo "[setup] waiting for the system package lock (another install is running: pid $holder), up to ${LOCK_WAIT} s ..." >&2
  fi
  if $SUDO env DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout="$LOCK_WAIT" "$@"; then return 0; fi
  holder=$(apt_lock_holder)
  if [ -n "$holder" ]; then
    echo "[setup] error: the system package lock is still held by pid $holder after ${LOCK_WAIT} s: let that install finish, then re-run make setup" >&2
    exit 1
  fi
  return 1
}
echo "[setup] installing mesa-vulkan-drivers from bookworm-backports (one time)"
apt_get update -qq -o Dir::Etc::sourcelist="$list" -o Dir::Etc::sourceparts=- -o APT::Get::List-Cleanup=0 \
  || apt_get update -qq
apt_get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
have_backports_mesa || { echo "[setup] error: backports mesa-vulkan-drivers did not install" >&2; exit 1; }
