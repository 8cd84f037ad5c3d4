#!/usr/bin/env bash
# kitchen-hard latency: reloc-run per configuration, interleaved rounds, wall clock per query
set -u
cd "$(dirname "$0")/../.."
lscpu | grep "Model name"; echo "SIMD: $(grep -o -w -E 'avx2|avx512[a-z_0-9]*|amx[a-z_0-9]*|avx_vnni' /proc/cpuinfo | sort -u | tr '\n' ' ')"
FULL=${FULL:?map folder}; M480=${M480:?map built with --local-side 480}; M320=${M320:?map built with --local-side 320}
OUT=${1:?usage: FULL=.. M480=.. M320=.. kitchen_hard_latency.sh OUT}; mkdir -p $OUT
for round in $(seq 1 ${ROUNDS:-2}); do
for cfg in "ort-full:onnxruntime:$FULL" "ov-full:openvino:$FULL" "ov-480:openvino:$M480" "ov-320:openvino:$M320"; do
  IFS=: read name eng map <<< "$cfg"
  rm -rf $OUT/$name-$round
  s=$(date +%s.%N)
  .venv/bin/reloc-run ${QUERIES:-/tmp/splits/kitchen-hard/query} --map $map --engine $eng --alpha auto --out $OUT/$name-$round > $OUT/$name-$round.log 2>&1
  e=$(date +%s.%N)
  echo "$name round $round wall $(echo "$e - $s" | bc) s; $(grep 'time per' $OUT/$name-$round.log); $(grep 'kitchen-hard/query' $OUT/$name-$round.log | cut -d'|' -f4,12)"
  .venv/bin/python scripts/speed/stages.py $OUT/$name-$round | grep -E "total" | sed "s/^/    /"
done; done
