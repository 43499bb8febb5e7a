#!/usr/bin/env bash
# Picasso interoperability check (by hand; not part of the test suite): creates
# .venv-picasso if missing, installs Picasso (picassosr from PyPI; PICASSO=... picks
# another requirement) and psflut into it, then runs scripts/_check_picasso.py: psflut
# localize on a small simulated movie with every output format, each file loaded with
# Picasso's own readers, and Picasso's spline MLE fitted with psflut export-spline
# --format picasso, its sigma and bias against psflut's CRB. Exit status 0 when every
# file loads and the spline fit is at the CRB. Arguments go to _check_picasso.py (--help).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PYTHON=${PYTHON:-python3}
PICASSO=${PICASSO:-picassosr==0.11.3}
VENV=.venv-picasso
if [ ! -x "$VENV/bin/python" ]; then
    echo "creating $VENV (Picasso and its dependencies, a few minutes)"
    "$PYTHON" -m venv "$VENV"
fi
LOG=$VENV/pip.log
if ! { "$VENV/bin/python" -m pip install --upgrade pip \
       && "$VENV/bin/python" -m pip install "$PICASSO" -e .; } >"$LOG" 2>&1; then
    tail -n 30 "$LOG"
    echo "check_picasso.sh: installing $PICASSO and psflut into $VENV failed (log: $LOG)" >&2
    exit 1
fi
# Picasso's GUI toolkit and sound module look for a display and audio on import.
export QT_QPA_PLATFORM=${QT_QPA_PLATFORM:-offscreen} MPLBACKEND=${MPLBACKEND:-Agg}
exec "$VENV/bin/python" scripts/_check_picasso.py "$@"
