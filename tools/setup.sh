#!/usr/bin/env bash
# What the tests need beside Rust: the Python client's packages (iceoryx2, numpy) and a headless
# browser with its WebDriver (Debian's chromium and chromium-driver) for the operator-station test.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install -q -r tools/py_client/requirements.txt
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
    sudo=""
    [ "$(id -u)" = 0 ] || sudo="sudo"
    $sudo apt-get update -q
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q chromium chromium-driver
fi
