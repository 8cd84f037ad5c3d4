"""Per-stage median / mean / p90 / max of reloc-run output folders (results.jsonl timings).
    python scripts/speed/stages.py RUN_DIR [RUN_DIR ...]
"""
import json,sys,numpy as np
for d in sys.argv[1:]:
    rs=[json.loads(l) for l in open(d+'/results.jsonl')]
    keys=sorted({k for r in rs for k in r.get('timings_ms',{})})
    print(d, len(rs), 'methods', {m:sum(r.get('method')==m for r in rs) for m in {r.get('method') for r in rs}})
    for k in keys:
        v=np.array([r['timings_ms'].get(k,0) for r in rs])
        print(f"  {k:28s} med {np.median(v):7.1f} mean {v.mean():7.1f} p90 {np.percentile(v,90):7.1f} max {v.max():7.1f}")
