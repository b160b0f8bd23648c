#!/usr/bin/env bash
# The whole chain on tiny data (about half a minute on 2 cores), then the report's table.
# `esc pipeline --scale small` is the same at a size whose curves mean something (~15 min).
set -euo pipefail
esc pipeline --scale smoke --out artifacts/examples/pipeline-smoke
cat artifacts/examples/pipeline-smoke/report/summary.md
