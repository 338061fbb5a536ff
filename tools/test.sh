#!/usr/bin/env bash
# Set up a fresh Debian machine (as root) and run the test suite:
# Debian's chromium for the browser tests and nginx for the load-balancer test, a .venv
# with the package and its test extras, then pytest. Safe to run again: each step is skipped or quick when already done.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

if [[ ! -x /usr/bin/chromium || ! -x /usr/sbin/nginx ]]; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update
    apt-get install -y --no-install-recommends chromium nginx
fi
[[ -x .venv/bin/python ]] || python3 -m venv .venv
.venv/bin/python -m pip install --quiet -e '.[test]'
.venv/bin/python -m pytest -q -n logical --dist loadfile "$@"  # every core; tests/conftest.py: solo tests
