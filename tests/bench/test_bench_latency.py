"""reloc-bench latency: configurations side by side on the embedded demo scene (real models, real frames)."""
from __future__ import annotations

import json

import cv2
from rgbd_reloc.runtime.cli.bench import main
from rgbd_reloc.runtime.io.demo import demo_dir


def test_latency_rows_for_each_engine(tmp_path, capsys):
    """Two engines, sequential and parallel stages, in two interleaved rounds of two queries each."""
    root = demo_dir()
    out = tmp_path / "lat.json"
    rc = main(["latency", str(root / "query"), "--map", str(root / "map"), "--engine", "onnxruntime,openvino",
               "--threads", "1", "--parallel", "off,on", "--rounds", "2", "--limit", "4",
               "--cache", str(tmp_path / "cache"), "--json", str(out), "--plot", str(tmp_path / "lat.png")])
    assert rc == 0
    rows = json.loads(out.read_text())["latency"]
    assert [(r["engine"], r["parallel"]) for r in rows] == [("onnxruntime", False), ("onnxruntime", True),
                                                            ("openvino", False), ("openvino", True)]
    stages = ("decode", "global_rgb", "global_depth", "retrieval", "local_features", "pose")
    for r in rows:
        assert r["queries"] == 4 and r["rounds"] == 2 and r["localized"] >= 3
        assert r["precision"] == "fp32" and r["threads"] == 1
        st = r["stages_ms"]
        assert all(len(r["stages_raw"][k]) == 4 for k in stages + ("total",))
        for k in stages + ("total",):
            assert st[k]["median"] > 0 and st[k]["p90"] >= st[k]["median"]
        parts = sum(st[k]["median"] for k in stages)
        if r["parallel"]:
            # the features overlap retrieval: the total is less than the stages' sum, and the
            # calling thread waited for them
            assert "local_features_wait" in st and "pose_prep" in st
            assert 0.4 * st["total"]["median"] < parts < 2.0 * st["total"]["median"]
        else:
            # one thread: the stages add up to (about) the total
            assert "local_features_wait" not in st
            assert 0.5 * st["total"]["median"] < parts < 1.5 * st["total"]["median"]
        assert r["peak_rss_mib"] > 50 and r["map_keyframes"] == 40
    img = cv2.imread(str(tmp_path / "lat.png"))
    assert img is not None and img.shape[1] >= 820 and (img < 250).any()   # a picture with bars
    table = capsys.readouterr().out
    assert "| xfeat | hybrid | onnxruntime | fp32 | 1 | no |" in table
    assert "| xfeat | hybrid | openvino | fp32 | 1 | yes |" in table
