#!/usr/bin/env bash
# kitchen-hard and -nocolor: reloc-run with the defaults and with the plain baseline, alternating,
# two rounds; prints reloc-run's own timing line (median / mean / p90 / max, the loop's wall clock).
# CACHE: the map cache (default: reloc-run's); a map built by older code may calibrate otherwise
set -u
cd "$(dirname "$0")/../.."
OUT=${1:?usage: defaults_vs_baseline.sh OUT}; mkdir -p "$OUT"
lscpu | grep "Model name"; echo "SIMD: $(grep -o -w -E 'avx2|avx512[a-z_0-9]*|amx[a-z_0-9]*|avx_vnni' /proc/cpuinfo | sort -u | tr '\n' ' ')"
for r in $(seq 1 "${ROUNDS:-2}"); do for p in kitchen-hard kitchen-hard-nocolor; do for c in default baseline; do
  o=$OUT/$p-$c-$r; rm -rf "$o"
  echo "$p $c round $r $(date +%T): $(.venv/bin/reloc-run "${SPLITS:-/tmp/splits}/$p/query" --map "${SPLITS:-/tmp/splits}/$p/map" --pose $c ${CACHE:+--cache-dir "$CACHE"} --out "$o" 2>/dev/null | grep 'time per')"
done; done; done
