#!/usr/bin/env bash
# Create .venv if missing, install psflut, run the main job on the built-in default optics.
source "$(dirname "$0")/_venv.sh" ""
exec .venv/bin/psflut demo "$@"
