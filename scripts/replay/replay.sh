#!/usr/bin/env bash
# Replay the same protocols on the installed code into OUT, for compare_runs.py against another
# code state's OUT (docs: BENCHMARKS.md, "Session 6").
#   scripts/replay/replay.sh OUT [SUITE_DIR] [SPLITS_DIR]
# SUITE_DIR: a suite from `reloc-synth suite SUITE_DIR --size ci` (default /tmp/suite-ci);
# SPLITS_DIR: folders from ../shared/tools/make_split.py kitchen-hard and kitchen-hard-nocolor
# (default /tmp/splits). Maps are built afresh into OUT/cache, so the map build is replayed too.
# PYTHON: the interpreter of the code state to replay (default: python3 on PATH).
set -euo pipefail
out=${1:?usage: replay.sh OUT [SUITE_DIR] [SPLITS_DIR]}
suite=${2:-/tmp/suite-ci}
splits=${3:-/tmp/splits}
py=${PYTHON:-python3}
lscpu | grep "Model name"
echo "SIMD flags: $(grep -o -w -E 'avx2|avx512[a-z_0-9]*|amx[a-z_0-9]*|avx_vnni' /proc/cpuinfo | sort -u | tr '\n' ' ')"
"$py" -m rgbd_reloc.runtime.cli.bench suite "$suite" --configs default,baseline --alpha auto --out "$out/runs" --cache-dir "$out/cache" \
  --protocol "kitchen-hard=$splits/kitchen-hard/map:$splits/kitchen-hard/query" \
  --protocol "kitchen-hard-nocolor=$splits/kitchen-hard-nocolor/map:$splits/kitchen-hard-nocolor/query" \
  --json "$out/suite.json"
