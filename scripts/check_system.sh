#!/usr/bin/env bash
# open3d needs the system library libusb-1.0 at import time. Install it when we can (root + apt),
# otherwise stop with the exact command to run.
set -eu
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "Installing libusb-1.0-0 (needed by open3d)..."
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    exit 0
fi
echo "ERROR: open3d needs the system library libusb-1.0, which is not installed." >&2
echo "Run:   sudo apt-get install -y libusb-1.0-0     (Debian/Ubuntu)" >&2
echo "Then run the make command again." >&2
exit 1
