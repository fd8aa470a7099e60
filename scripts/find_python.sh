#!/usr/bin/env bash
# Prints the path of a Python that really runs, of version MIN or newer (and at most MAX when given).
# Usage: scripts/find_python.sh [MIN [MAX]]   (default: 3.12, no maximum: tlcbench's own .venv)
# Without MAX: python3.12, python3.13, python3 on PATH first, then pyenv's versions oldest first. With MAX (the
# environments of other projects' code, whose pins need an older Python): pythonMAX down to pythonMIN, python3, then
# pyenv's versions in the range newest first.
# (A pyenv shim named python3.12 exists even when pyenv's global version is 3.11 and then fails: hence the run test.)
set -u
MIN=${1:-3.12}
MAX=${2:-}
min_minor=${MIN#3.}
max_minor=${MAX#3.}
ok() {
  "$1" -c "import sys; sys.exit(0 if (3, $min_minor) <= sys.version_info[:2] <= (3, ${max_minor:-99}) else 1)" \
    >/dev/null 2>&1
}
names=()
if [ -z "$MAX" ]; then
  for minor in $(seq "$min_minor" 13); do names+=("python3.$minor"); done
else
  for minor in $(seq "$max_minor" -1 "$min_minor"); do names+=("python3.$minor"); done
fi
for name in "${names[@]}" python3; do
  if command -v "$name" >/dev/null 2>&1 && ok "$name"; then
    "$name" -c 'import sys; print(sys.executable)'
    exit 0
  fi
done
if command -v pyenv >/dev/null 2>&1; then
  order=$([ -z "$MAX" ] && echo "-V" || echo "-rV")
  for dir in $(ls -d "$(pyenv root)"/versions/3.* 2>/dev/null | sort $order); do
    if ok "$dir/bin/python"; then
      echo "$dir/bin/python"
      exit 0
    fi
  done
fi
echo "error: no Python ${MIN}${MAX:+-$MAX}${MAX:-+} found (looked for ${names[*]}, python3 on PATH and pyenv's versions)" >&2
exit 1
