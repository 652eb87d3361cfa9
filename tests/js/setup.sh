#!/usr/bin/env bash
# Install the node test's packages (@mcap/core, @mcap/support, @foxglove/schemas, ajv) into
# tests/js/node_modules. Needs the npm registry, so run it outside the test session's private
# network namespace (the CI script calls it before `make test`). Skips quietly without npm.
set -euo pipefail
cd "$(dirname "$0")"
if ! command -v npm >/dev/null 2>&1; then
  echo "tests/js/setup.sh: npm not found; the @mcap/core node test will skip" >&2
  exit 0
fi
npm install --no-audit --no-fund
