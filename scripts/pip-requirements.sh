#!/usr/bin/env bash
# Installs a requirements file into the project virtualenv once: again only
# when the file changes (a sha stamp per file in the venv). Run after
# scripts/env.sh is sourced: `bash scripts/pip-requirements.sh FILE`.
set -euo pipefail
reqs="$1"
stamp="$VIRTUAL_ENV/.vadf-$(basename "$reqs" .txt).sha"
want="$(sha256sum "$reqs" | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "pip-requirements: installing $reqs" >&2
  "$VIRTUAL_ENV/bin/python" -m pip install -q -r "$reqs" >&2
  echo "$want" > "$stamp"
fi
