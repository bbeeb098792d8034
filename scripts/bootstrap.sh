#!/usr/bin/env bash
# Creates .venv/ in the repository root with the pinned dependencies and this package
# (console scripts on .venv/bin). Safe to run again: it only installs what changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
python="${PYTHON:-python3}"
# pip here may be configured with local mirrors that do not exist on every machine; its
# warnings about them are noise, so they are filtered (errors still fail the script).
pip_quiet() { "$venv/bin/pip" "$@" --quiet 2> >(grep -v "^WARNING: Location .* is ignored" >&2); }
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
  pip_quiet install --upgrade pip
fi
stamp="$venv/.requirements.sha"
want="$(sha256sum "$root/requirements.txt" "$root/setup.py" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  pip_quiet install -r "$root/requirements.txt"
  pip_quiet install --no-deps -e "$root"
  echo "$want" > "$stamp"
fi
# byte-compile the package once: with PYTHONDONTWRITEBYTECODE set (as on these machines) every
# node, CLI and test process would compile its sources again (about 0.25 s of a 1 s start, measured)
"$venv/bin/python" -m compileall -q "$root/stage_control" "$root/stage_sim" "$root/test"
# compile the numba kernels into their cache once, so that the first test, node or demo run
# does not spend half a minute compiling (about a second when the cache is warm)
"$venv/bin/python" "$root/scripts/compile_kernels.py"
