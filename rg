#!/usr/bin/env bash
# rampguide launcher: creates (or reuses) the project's own virtual environment in .venv,
# installs the project and its dependencies when pyproject.toml changed, then runs
#   ./rg test [pytest args]   the test suite
#   ./rg <subcommand> ...      the rampguide command (./rg demo, ./rg sim compare, ...)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="$here/.venv"
py="${PYTHON:-$(command -v python3.11 || command -v python3)}"
if [ ! -x "$venv/bin/python" ]; then
    echo "rg: creating virtual environment in $venv" >&2
    "$py" -m venv "$venv"
fi
want="$(cat "$here/pyproject.toml" | sha256sum | cut -d' ' -f1)"
stamp="$venv/.rampguide-installed"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "rg: installing rampguide and its dependencies into $venv (first run takes a few minutes)" >&2
    "$venv/bin/python" -m pip install --quiet --upgrade pip >&2
    "$venv/bin/python" -m pip install --quiet -e "$here[dev]" >&2
    echo "$want" > "$stamp"
fi
cd "$here"
if [ "${1:-}" = "test" ]; then
    shift
    exec "$venv/bin/python" -m pytest "$@"
fi
exec "$venv/bin/rampguide" "$@"
