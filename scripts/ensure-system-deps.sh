#!/usr/bin/env bash
# Installs the system libraries the Python wheels need but do not ship.
#   libusb-1.0-0: loaded by open3d-cpu (renderer, classical RGB-D odometry) at import time.
# As root it installs what is missing with apt-get; otherwise it says what to install and fails.
set -euo pipefail

missing=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then
    missing+=(libusb-1.0-0)
fi
[ ${#missing[@]} -eq 0 ] && exit 0

if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing system packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    exit 0
fi

echo "error: missing system libraries needed by open3d-cpu: ${missing[*]}" >&2
echo "       install them as root, e.g. 'sudo apt-get install ${missing[*]}', then run make again" >&2
exit 1
