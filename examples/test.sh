#!/usr/bin/env bash
# Quick start, command 2: set up the environment (with test tools) and run the whole test suite.
set -euo pipefail
source "$(dirname "$0")/_env.sh"
cd "$ROOT"
exec python -m pytest "$@"
