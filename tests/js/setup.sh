#!/usr/bin/env bash
# Install the node tests' packages (@mcap/core, @mcap/support, @foxglove/schemas, ajv; Foxglove Studio
# 1.48 = @foxglove/studio-base + react 17 + playwright-core, for tests/test_foxglove_studio.py) into
# tests/js/node_modules. Needs the npm registry, so run it outside the test session's private
# network namespace (the CI script calls it before `make test`). Skips quietly without npm.
set -euo pipefail
cd "$(dirname "$0")"
if ! command -v npm >/dev/null 2>&1; then
  echo "tests/js/setup.sh: npm not found; the @mcap/core node test will skip" >&2
  exit 0
fi
npm install --no-audit --no-fund
