#!/usr/bin/env bash
# Create .venv if missing, install psflut with its test extras, run the whole test suite.
source "$(dirname "$0")/_venv.sh" "[test]"
exec .venv/bin/python -m pytest "$@"
