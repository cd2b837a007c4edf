#!/usr/bin/env bash
# Creates (once) and updates (when pyproject.toml changes) the project's virtual environment in
# .venv, using only Python 3.11 and pip. Sourced by the quick-start scripts.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null 2>&1 || python=python3
if [[ ! -x "$venv/bin/python" ]]; then
  echo "[auxrl] creating $venv" >&2
  "$python" -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --upgrade pip
fi
stamp="$venv/.auxrl-installed"
extras="${AUXRL_EXTRAS:-dev}"
want="$(sha256sum "$root/pyproject.toml" | cut -c1-16)-$extras"
if [[ ! -f "$stamp" || "$(cat "$stamp")" != "$want" ]]; then
  echo "[auxrl] installing the project with extras [$extras] into $venv (first time: a few minutes)" >&2
  "$venv/bin/python" -m pip install --quiet -e "$root[$extras]"
  echo "$want" >"$stamp"
fi
export PATH="$venv/bin:$PATH"
