#!/usr/bin/env bash
# Installs the Python packages the independent (non-Rust) checks need, from PyPI.
# Idempotent: a package already installed at the pinned version is skipped.
# Usage: bash tools/setup.sh        (as root or in a venv; prints one line saying what it did)
#        bash tools/setup.sh --export   also the packages of tools/python/export_policy.py (torch,
#                                       onnx, onnxruntime): not needed by the tests, and large (PyPI's
#                                       Linux torch wheel brings its CUDA libraries: ~2.9 GB to download,
#                                       ~5 GB installed, a few minutes)
set -euo pipefail

# "pip-name==version import-name", one a line. Extend here.
#   mcap                       the validating reader of ../shared/tools/check_mcap.py; the writer of
#                              tools/python/make_foxglove_mcap.py
#   protobuf                   the runtime of the Foxglove schemas (7.x reads their generated code)
#   foxglove-schemas-protobuf  Foxglove's well-known schemas as Python classes (make_foxglove_mcap.py)
#   rerun-sdk                  the `rerun` CLI (mcap check/convert, rrd verify) and rerun.chunk.RrdReader
#                              of tools/python/check_rerun.py; brings numpy and pyarrow
#   pybullet                   the PyBullet IK baseline of `dexflow bench ik` (tools/python/bench_pybullet_ik.py)
PACKAGES=(
    "iceoryx2==0.10.0 iceoryx2"
    "mcap==1.6.0 mcap"
    "protobuf==7.37.0 google.protobuf"
    "foxglove-schemas-protobuf==0.4.0 foxglove_schemas_protobuf"
    "rerun-sdk==0.41.0 rerun"
    "pybullet==3.2.7 pybullet"
)

# Installed only with --export: what tools/python/export_policy.py needs to write a policy model
# directory (operators/policy/MODEL_FORMAT.md).
#   torch        builds the networks and exports them to ONNX. Installed with its dependencies: the
#                PyPI wheel links its CUDA libraries (libcudart, cuBLAS, cuDNN, ...), so `--no-deps`
#                gives a torch that does not import, even for CPU work
#   onnx         the exporter's output format; onnx.checker
#   onnxruntime  runs the exported networks for the golden outputs and the latency figures
EXPORT_PACKAGES=(
    "torch==2.15.0 torch"
    "onnx==1.23.2 onnx"
    "onnxruntime==1.32.0 onnxruntime"
)

for arg in "$@"; do
    case "$arg" in
        --export) PACKAGES+=("${EXPORT_PACKAGES[@]}") ;;
        *)
            echo "setup.sh: error: unknown argument '$arg' (usage: bash tools/setup.sh [--export])" >&2
            exit 2
            ;;
    esac
done

PYTHON="${PYTHON:-python3}"

if ! command -v "$PYTHON" >/dev/null 2>&1; then
    echo "setup.sh: error: $PYTHON not found; install python3 (apt-get install python3 python3-pip)" >&2
    exit 1
fi

missing_packages() {
    # Prints, one a line, those of the entries "$@" ("pip-name==version import-name") whose package is
    # not installed at that version or does not import. One Python run for all of them (pip show takes
    # a second or two each), so a run with nothing to do stays quick.
    "$PYTHON" - "$@" <<'PY'
import importlib
import importlib.metadata
import sys

for entry in sys.argv[1:]:
    spec, module = entry.split(" ", 1)
    name, version = spec.split("==", 1)
    try:
        ok = importlib.metadata.version(name) == version
        if ok:
            importlib.import_module(module)
    except BaseException:  # not installed, or installed but broken
        ok = False
    if not ok:
        print(entry)
PY
}

if ! missing="$(missing_packages "${PACKAGES[@]}" 2>/dev/null)"; then
    missing="$(printf '%s\n' "${PACKAGES[@]}")"
fi
wanted=()
skipped=()
for entry in "${PACKAGES[@]}"; do
    spec="${entry%% *}"
    if printf '%s\n' "$missing" | grep -qxF -- "$entry"; then
        wanted+=("$spec")
    else
        skipped+=("$spec")
    fi
done

if [ "${#wanted[@]}" -gt 0 ]; then
    if ! "$PYTHON" -m pip --version >/dev/null 2>&1; then
        echo "setup.sh: error: pip for $PYTHON not found; install it (apt-get install python3-pip)" >&2
        exit 1
    fi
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
    if ! missing="$(missing_packages "${PACKAGES[@]}")" || [ -n "$missing" ]; then
        if [ -z "$missing" ]; then
            echo "setup.sh: error: $PYTHON failed while checking the installed packages" >&2
        fi
        printf '%s\n' "$missing" | while read -r spec module; do
            [ -n "$spec" ] && echo "setup.sh: error: $spec does not import as '$module' after installing" >&2
        done
        exit 1
    fi
    echo "setup.sh: installed ${wanted[*]}${skipped:+; already present: ${skipped[*]}}"
else
    echo "setup.sh: nothing to do; already present: ${skipped[*]}"
fi
