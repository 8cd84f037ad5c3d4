"""XFeat alone at several input sizes, each engine/precision/thread count: median ms of 12 runs (BENCHMARKS.md, "Session 7").
    python scripts/speed/xfeat_sizes.py
"""
import time, numpy as np, glob, cv2, sys
from rgbd_reloc.runtime.inference.onnx_model import OnnxModel, default_model_path
imgs=[cv2.imread(p) for p in sorted(glob.glob('/tmp/splits/kitchen-hard/query/color/*'))[:6]]
def bench(m, x, n=12):
    m.run(x); ts=[]
    for i in range(n):
        t=time.perf_counter(); m.run(x); ts.append((time.perf_counter()-t)*1e3)
    return np.median(ts)
for eng in ['onnxruntime','openvino']:
  for prec in ['fp32','int8']:
    for th in [1,2]:
        try: m=OnnxModel(default_model_path('local',prec),threads=th,backend=eng)
        except Exception as e: print(eng,prec,e); continue
        row=[]
        for (h,w) in [(480,640),(352,480),(320,416),(256,320),(224,288)]:
            x=np.random.rand(1,3,h,w).astype(np.float32)
            row.append(f"{w}x{h}:{bench(m,x):.1f}")
        print(eng,prec,'threads',th,' '.join(row), flush=True)
