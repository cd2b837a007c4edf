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
  # setuptools warns, in a box, at every editable install that a folder named like a package may shadow it: said
  # for every project, actionable for none (auxrl's packages are the folders themselves).
  PYTHONWARNINGS="ignore:Editable installation" "$venv/bin/python" -m pip install --quiet -e "$root[$extras]"
  echo "$want" >"$stamp"
fi
case ":$PATH:" in *":$venv/bin:"*) auxrl_on_path=1 ;; *) auxrl_on_path= ;; esac  # before this script: the user's
export PATH="$venv/bin:$PATH"
