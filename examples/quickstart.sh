#!/usr/bin/env bash
# Quick start, command 1: set up the environment and run the main job on the built-in synthetic subject.
set -euo pipefail
source "$(dirname "$0")/_env.sh"
cd "$ROOT"
exec bash examples/pipeline.sh "$@"
