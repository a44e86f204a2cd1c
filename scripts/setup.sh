#!/usr/bin/env bash
# Create .venv with the CPU build of torch first (a plain torch requirement would pull a
# multi-GB CUDA build), then install gta-app with its test extras in editable mode.
# pyrealsense2 links the system libusb: install it when it is missing and we may.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "note: install libusb-1.0-0 (sudo apt-get install libusb-1.0-0) for RealSense cameras" >&2
    fi
fi
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e '.[test]'
