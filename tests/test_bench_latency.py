"""reloc-bench latency: configurations side by side on the embedded demo scene (real models, real frames)."""
from __future__ import annotations

import json

from rgbd_reloc.runtime.cli.bench import main
from rgbd_reloc.runtime.demo import demo_dir


def test_latency_rows_for_each_engine(tmp_path, capsys):
    root = demo_dir()
    out = tmp_path / "lat.json"
    rc = main(["latency", str(root / "query"), "--map", str(root / "map"), "--engine", "onnxruntime,openvino",
               "--threads", "1", "--limit", "4", "--cache", str(tmp_path / "cache"), "--json", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())["latency"]
    assert [r["engine"] for r in rows] == ["onnxruntime", "openvino"]
    for r in rows:
        assert r["queries"] == 4 and r["localized"] >= 3
        assert r["precision"] == "fp32" and r["threads"] == 1
        st = r["stages_ms"]
        for k in ("decode", "global_rgb", "global_depth", "retrieval", "local_features", "pose", "total"):
            assert st[k]["median"] > 0 and st[k]["p90"] >= st[k]["median"]
        # the stages add up to (about) the total
        parts = sum(st[k]["median"] for k in ("decode", "global_rgb", "global_depth", "retrieval",
                                             "local_features", "pose"))
        assert 0.5 * st["total"]["median"] < parts < 1.5 * st["total"]["median"]
        assert r["peak_rss_mib"] > 50 and r["map_keyframes"] == 40
    table = capsys.readouterr().out
    assert "| xfeat | onnxruntime | fp32 | 1 |" in table and "| xfeat | openvino | fp32 | 1 |" in table
