#!/usr/bin/env bash
# reloc-run of one query folder against one map, the engines interleaved in rounds on the same frames
#   bash scripts/speed/engine_rounds.sh QUERIES MAP OUT [ROUNDS]   (ENGINES="openvino onnxruntime")
# The map is built (or found) in OUT/cache by a one-frame run first, so that no timed run builds it.
set -u
cd "$(dirname "$0")/../.."
Q=${1:?usage: engine_rounds.sh QUERIES MAP OUT [ROUNDS]}; M=${2:?map folder or frame directory}; OUT=${3:?output folder}
mkdir -p "$OUT"
lscpu | grep "Model name"; echo "SIMD: $(grep -o -w -E 'avx2|avx512[a-z_0-9]*|amx[a-z_0-9]*|avx_vnni' /proc/cpuinfo | sort -u | tr '\n' ' ')"
.venv/bin/reloc-run "$Q" --map "$M" --engine openvino --cache-dir "$OUT/cache" --limit 1 --out "$OUT/warm" > "$OUT/warm.log" 2>&1
for round in $(seq 1 "${4:-2}"); do for eng in ${ENGINES:-openvino onnxruntime}; do
  rm -rf "$OUT/$eng-$round"
  .venv/bin/reloc-run "$Q" --map "$M" --engine "$eng" --cache-dir "$OUT/cache" --out "$OUT/$eng-$round" > "$OUT/$eng-$round.log" 2>&1
  echo "$eng round $round: $(grep 'time per' "$OUT/$eng-$round.log")"
  .venv/bin/python scripts/speed/stages.py "$OUT/$eng-$round" | grep -E "methods| total| local_features | global_rgb | pose | pose\.| decode| retrieval"
done; done
