#!/usr/bin/env bash
# Installs the Python packages the independent (non-Rust) checks need, from PyPI.
# Idempotent: a package already installed at the pinned version is skipped.
# Usage: bash tools/setup.sh        (as root or in a venv; prints one line saying what it did)
set -euo pipefail

# "pip-name==version import-name", one a line. Extend here (e.g. mcap, rerun-sdk).
PACKAGES=(
    "iceoryx2==0.10.0 iceoryx2"
)

PYTHON="${PYTHON:-python3}"

if ! command -v "$PYTHON" >/dev/null 2>&1; then
    echo "setup.sh: error: $PYTHON not found; install python3 (apt-get install python3 python3-pip)" >&2
    exit 1
fi
if ! "$PYTHON" -m pip --version >/dev/null 2>&1; then
    echo "setup.sh: error: pip for $PYTHON not found; install it (apt-get install python3-pip)" >&2
    exit 1
fi

installed_version() {
    # Prints the installed version of pip package $1, or nothing.
    "$PYTHON" -m pip show --disable-pip-version-check "$1" 2>/dev/null | sed -n 's/^Version: //p'
}

wanted=()
skipped=()
for entry in "${PACKAGES[@]}"; do
    spec="${entry%% *}"
    module="${entry##* }"
    name="${spec%%==*}"
    version="${spec#*==}"
    if [ "$(installed_version "$name")" = "$version" ] && "$PYTHON" -c "import $module" >/dev/null 2>&1; then
        skipped+=("$spec")
    else
        wanted+=("$spec")
    fi
done

if [ "${#wanted[@]}" -gt 0 ]; then
    # Debian's system Python refuses pip installs outside a venv (PEP 668) unless told otherwise.
    PIP_EXTRA=()
    if [ -z "${VIRTUAL_ENV:-}" ] \
        && "$PYTHON" -m pip install --help 2>/dev/null | grep -q -- '--break-system-packages'; then
        PIP_EXTRA+=(--break-system-packages)
    fi
    if [ "$(id -u)" = 0 ]; then
        export PIP_ROOT_USER_ACTION=ignore
    fi
    log="$(mktemp)"
    if ! "$PYTHON" -m pip install --quiet --disable-pip-version-check "${PIP_EXTRA[@]}" "${wanted[@]}" >"$log" 2>&1; then
        echo "setup.sh: error: pip install ${wanted[*]} failed:" >&2
        cat "$log" >&2
        rm -f "$log"
        exit 1
    fi
    rm -f "$log"
    for entry in "${PACKAGES[@]}"; do
        spec="${entry%% *}"
        module="${entry##* }"
        name="${spec%%==*}"
        version="${spec#*==}"
        if [ "$(installed_version "$name")" != "$version" ] || ! "$PYTHON" -c "import $module" >/dev/null 2>&1; then
            echo "setup.sh: error: $spec does not import as '$module' after installing" >&2
            exit 1
        fi
    done
    echo "setup.sh: installed ${wanted[*]}${skipped:+; already present: ${skipped[*]}}"
else
    echo "setup.sh: nothing to do; already present: ${skipped[*]}"
fi
