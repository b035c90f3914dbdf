#!/usr/bin/env bash
# Creates or updates the project's Python venv `.venv/` from requirements.txt, idempotently:
# when the venv exists and requirements.txt has not changed since the last install, it does
# nothing (well under a second). Prints nothing on success unless asked:
#   scripts/setup.sh              ensure the venv
#   scripts/setup.sh --ort-path   ensure the venv, then print the libonnxruntime path
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
req="$root/requirements.txt"
stamp="$venv/.requirements.sha256"
python="${PYTHON:-python3}"

want="$(sha256sum "$req" | cut -d' ' -f1)"
if [[ ! -x "$venv/bin/python" ]]; then
    echo "setup: creating $venv" >&2
    "$python" -m venv "$venv"
fi
if [[ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]]; then
    echo "setup: installing requirements.txt into .venv (once)" >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req" >&2
    echo "$want" >"$stamp"
fi

ort="$(ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.* 2>/dev/null | sort -V | tail -n 1 || true)"
if [[ -z "$ort" ]]; then
    echo "setup: libonnxruntime not found in $venv (is the onnxruntime wheel installed?)" >&2
    exit 1
fi
if [[ "${1:-}" == "--ort-path" ]]; then
    echo "$ort"
fi
