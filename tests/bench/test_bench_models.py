"""reloc-bench models (runtime/bench_models.py; with torch rows through ``python -m
rgbd_reloc.export.bench models``) and what it rests on: the torch eager twins of the shipped
networks (export/bench.py) and OnnxModel's OpenVINO backend, on the real models in
models/ and real kitchen-hard query frames written by the shared protocol tool. No speed is
asserted: only that every row is measured and that the outputs agree."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from rgbd_reloc.runtime.bench.models import NETWORKS, compute_ratios, resolve_threads
from rgbd_reloc.runtime.core.choices import PRECISIONS
from rgbd_reloc.runtime.core.errors import ModelError
from rgbd_reloc.runtime.inference.onnx_model import OnnxModel, default_model_path
from rgbd_reloc.runtime.inference.preprocess import prepare


def _blocked(modules: tuple[str, ...]) -> str:
    """Code that makes importing any of ``modules`` (or their submodules) fail in this process."""
    return textwrap.dedent(f"""
        import importlib.abc, sys
        class _Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if any(name == m or name.startswith(m + ".") for m in {modules!r}):
                    raise ImportError(name + " is blocked in this process")
        sys.meta_path.insert(0, _Block())
    """)


def run_blocked(modules: tuple[str, ...], code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _blocked(modules) + textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def hard_query(make_split_tool, kitchen_dir, tmp_path_factory):
    """kitchen-hard/query (640x480 7-Scenes frames) as the protocol tool writes it."""
    root = tmp_path_factory.mktemp("split")
    subprocess.run([sys.executable, str(make_split_tool), "kitchen-hard", str(root / "kitchen-hard")],
                   check=True, capture_output=True)
    return root / "kitchen-hard" / "query"


@pytest.fixture(scope="module")
def frame(hard_query):
    from rgbd_reloc.runtime.io.frames import open_frames
    fr = open_frames(hard_query)[0]
    return {"color": fr.color(), "depth": fr.depth()}


def _input(net, model, frame):
    return prepare(frame["depth"] if net == "global-depth" else frame["color"], model.meta)[0]


def _has_openvino() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def test_models_command_measures_every_row(hard_query, xfeat_weights, tmp_path, capsys):
    pytest.importorskip("torch")
    from rgbd_reloc.export.bench import main  # reloc-bench models with the export side's torch twins
    out = tmp_path / "models.json"
    assert main(["models", str(hard_query), "--runs", "2", "--limit", "2", "--warmup", "1", "--gap-ms", "0",
                 "--threads", "1,0", "--xfeat-weights", str(xfeat_weights), "--profile", "off",
                 "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    threads = resolve_threads("1,0")
    assert res["threads"] == threads and len(res["frames"]) == 2 and res["input_size"] == [640, 480]
    backends = ["onnxruntime"] + (["openvino"] if _has_openvino() else [])
    want = {(n, "network", b, p, t) for n in NETWORKS for b in backends for p in PRECISIONS for t in threads}
    want |= {("xfeat", "extractor", b, p, t) for b in backends for p in PRECISIONS for t in threads}
    if _has_openvino():
        want |= {(n, s, "openvino-bf16", "fp32", t) for n, s in [(n, "network") for n in NETWORKS]
                 + [("xfeat", "extractor")] for t in threads}
    want |= {(n, "network", "torch", "fp32", t) for n in NETWORKS for t in threads}
    want |= {(n, "extractor", "opencv", "-", t) for n in ("orb", "sift", "asift") for t in threads}
    got = {(r["network"], r["stage"], r["backend"], r["precision"], r["threads"]) for r in res["rows"]}
    assert got == want
    for r in res["rows"]:
        assert r["n"] == 2 and 0 < r["median_ms"] <= r["p90_ms"], r
    for key in ("load_average_start", "load_average_end"):
        assert len(res[key]) == 3 and all(v >= 0 for v in res[key])
    # a ratio for every network and thread count, ORT vs torch included
    assert {(r["network"], r["threads"]) for r in res["ratios"]} == {(n, t) for n in NETWORKS for t in threads}
    assert all(r["ort_fp32_over_torch"] > 0 for r in res["ratios"])
    # parity against onnxruntime fp32: torch eager and OpenVINO fp32 agree tightly
    for net in NETWORKS:
        assert max(res["parity"][net]["torch_eager_vs_ort_fp32"].values()) < 1e-4
        if _has_openvino():
            assert max(res["parity"][net]["openvino_fp32_vs_ort_fp32"].values()) < 1e-4
    assert res["profile"] == []
    assert "| xfeat | extractor | ORT | fp32 |" in printed and "ORT fp32 vs torch" in printed
    assert "Load average" in printed and "torch eager vs ort fp32" in printed


def test_models_command_profiles_onnxruntime_and_torch(hard_query, tmp_path, capsys):
    pytest.importorskip("torch")
    from rgbd_reloc.export.bench import main  # reloc-bench models with the export side's torch twins
    out = tmp_path / "p.json"
    assert main(["models", str(hard_query), "--runs", "2", "--limit", "1", "--warmup", "0", "--threads", "1",
                 "--networks", "global-rgb,global-depth", "--precisions", "fp32", "--backends", "onnxruntime,openvino,torch",
                 "--opencv", "", "--profile", "all", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [p["network"] for p in res["profile"]] == ["global-rgb", "global-depth"]
    for p in res["profile"]:
        # convolutions are where both spend most of their time
        assert p["runs"] == 20 and p["ops_ms"][0]["op"] in ("Conv", "FusedConv")
        # the nodes run inside the runs (one thread, one after another): their time is at most the
        # runs' own, and most of it (the session's overhead around them is small); means both, so
        # that one run slowed by other work on the machine counts the same on both sides
        assert 0.3 * p["model_run_mean_ms"] < p["node_time_mean_ms"] <= p["model_run_mean_ms"] + 0.02
        assert abs(sum(o["share"] for o in p["ops_ms"]) - 1.0) < 0.01
        assert p["torch"]["runs"] == 20 and any("conv" in o["op"] for o in p["torch"]["ops_ms"][:3])
        if _has_openvino():
            assert p["openvino"]["runs"] == 20 and p["openvino"]["ops_ms"][0]["op"] == "Convolution"
    assert "onnxruntime profile, global-depth.onnx at 1 thread(s)" in capsys.readouterr().out


@pytest.mark.parametrize("net", NETWORKS)
def test_torch_eager_twin_matches_onnxruntime_on_a_real_frame(net, frame, xfeat_weights):
    pytest.importorskip("torch")
    from rgbd_reloc.export.bench import torch_runner
    path = default_model_path(net)
    model = OnnxModel(path, threads=1)
    x = _input(net, model, frame)
    runner, what = torch_runner(net, path, xfeat_weights)
    ref, got = model.run(x), runner.outputs(x)
    assert set(got) == set(ref)
    for k in ref:
        assert got[k].shape == ref[k].shape
        assert np.abs(got[k] - ref[k]).max() < 1e-4, (net, k, what)
    if net != "xfeat":
        # the test can fail: the same architecture at its initial weights is far off
        import torch
        from rgbd_reloc.export.global_net import GlobalNet
        torch.manual_seed(0)
        fresh = GlobalNet(model.meta["conf"]).eval()
        with torch.inference_mode():
            d = fresh(torch.from_numpy(x)).numpy()
        assert np.abs(d - ref["descriptor"]).max() > 1e-2


def test_global_rebuild_refuses_a_graph_it_cannot_map(tmp_path):
    pytest.importorskip("torch")
    import onnx
    from rgbd_reloc.export.bench import global_net_from_onnx
    m = onnx.load(str(default_model_path("global-depth")))
    for init in m.graph.initializer:
        if init.name == "netvlad.centroids":
            init.name = "renamed"
    for node in m.graph.node:
        node.input[:] = ["renamed" if i == "netvlad.centroids" else i for i in node.input]
    bad = tmp_path / "bad.onnx"
    onnx.save(m, str(bad))
    with pytest.raises(ValueError, match="centroids"):
        global_net_from_onnx(bad)


@pytest.mark.skipif(not _has_openvino(), reason="openvino not installed (pip install 'rgbd-reloc[openvino]')")
@pytest.mark.parametrize("net", NETWORKS)
def test_openvino_backend_matches_onnxruntime(net, frame):
    for prec, tol in (("fp32", 1e-4), ("fp16", 2e-2)):
        path = default_model_path(net, prec)
        a = OnnxModel(path, threads=1)
        b = OnnxModel(path, threads=1, backend="openvino")
        assert b.meta == a.meta and b.kind == a.kind and b.output_names == a.output_names
        assert b.input_name == a.input_name and b.input_type == a.input_type
        x = _input(net, a, frame)
        ra, rb = a.run(x), b.run(x)
        for k in ra:
            assert rb[k].dtype == np.float32 and rb[k].shape == ra[k].shape
            assert np.abs(ra[k] - rb[k]).max() < tol, (net, prec, k)
        first = {k: v.copy() for k, v in rb.items()}
        other = b.run(np.ascontiguousarray(x[..., ::-1]) if net == "xfeat" else x * 0.5)
        for k in rb:   # the returned arrays are not the request's reused buffers
            assert np.array_equal(rb[k], first[k])
        assert any(not np.array_equal(other[k], first[k]) for k in rb)
    if net == "xfeat":
        # a second input size recompiles for that shape and still matches
        small = np.ascontiguousarray(x[:, :, :256, :320])
        ra, rb = a.run(small), b.run(small)
        assert all(np.abs(ra[k] - rb[k]).max() < 2e-2 for k in ra)


@pytest.mark.skipif(not _has_openvino(), reason="openvino not installed (pip install 'rgbd-reloc[openvino]')")
def test_bf16_engine_runs_the_input_normalisation_apart_in_f32(frame):
    """XFeat and global-rgb normalise their grey input with an instance norm (OpenVINO's MVN, ~20x
    slower in bf16): with the bf16 hint that head is compiled apart in f32, and the outputs come
    closer to f32 than the uncut graph's (mean deviation of XFeat's heatmap 0.0004-0.0005 against
    0.0009-0.0010 measured). A graph without such a head, or whose rest reads the input again, is
    not cut."""
    import openvino as ov
    import openvino.opset13 as opset
    from rgbd_reloc.runtime.inference.openvino_head import split_f32_head
    core = ov.Core()
    for net in ("xfeat", "global-rgb"):
        path = default_model_path(net)
        bf = OnnxModel(path, threads=2, backend="openvino-bf16")
        f32 = OnnxModel(path, threads=2, backend="openvino")
        x = _input(net, f32, frame)
        ra, rb = f32.run(x), bf.run(x)
        head, req, _ = next(iter(bf._ov_compiled.values()))
        assert head is not None, net
        assert next(iter(f32._ov_compiled.values()))[0] is None      # f32: one graph
        m = core.read_model(str(path))
        m.reshape({m.inputs[0].get_any_name(): list(x.shape)})
        h, t = split_f32_head(m)
        kinds = [op.get_type_name() for op in h.get_ordered_ops()]
        assert "MVN" in kinds and "Convolution" not in kinds
        assert [o.get_partial_shape() for o in t.outputs] == [o.get_partial_shape() for o in m.outputs]
        assert len(m.get_ordered_ops()) > len(t.get_ordered_ops())      # the model itself is untouched
        for k in ra:
            assert rb[k].shape == ra[k].shape
            assert np.abs(ra[k] - rb[k]).mean() < 0.004, (net, k)
        if net == "xfeat" and "BF16" in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
            uncut = core.compile_model(m, "CPU", {"INFERENCE_PRECISION_HINT": "bf16"}).create_infer_request()
            ru = uncut.infer({0: x})
            heat = f32.output_names.index("keypoint_prob")
            cut_dev = np.abs(rb["keypoint_prob"] - ra["keypoint_prob"]).mean()
            assert cut_dev < 0.8 * np.abs(ru[heat] - ra["keypoint_prob"]).mean()
    # no MVN before the first convolution, and a rest that reads the input again: no cut
    p = opset.parameter([1, 1, 32, 32], np.float32)
    w = opset.constant(np.ones((4, 1, 3, 3), np.float32))
    conv = opset.convolution(p, w, [1, 1], [1, 1], [1, 1], [1, 1])
    assert split_f32_head(ov.Model([conv.output(0)], [p])) is None
    p = opset.parameter([1, 1, 32, 32], np.float32)
    norm = opset.mvn(p, opset.constant(np.array([2, 3], np.int64)), True, 1e-5, "inside_sqrt")
    conv = opset.convolution(norm, w, [1, 1], [1, 1], [1, 1], [1, 1])
    again = opset.add(conv, opset.reduce_mean(p, opset.constant(np.array([1, 2, 3], np.int64)), True))
    assert split_f32_head(ov.Model([again.output(0)], [p])) is None


def test_openvino_backend_errors_are_clear(tmp_path):
    with pytest.raises(ModelError, match="unknown backend"):
        OnnxModel(default_model_path("global-depth"), backend="tensorrt")
    r = run_blocked(("openvino",), """
        from rgbd_reloc.runtime.inference.onnx_model import ModelError, OnnxModel, default_model_path
        try:
            OnnxModel(default_model_path("global-depth"), backend="openvino")
        except ModelError as e:
            print("ERR", e)
        OnnxModel(default_model_path("global-depth"))   # onnxruntime still fine
    """)
    assert r.returncode == 0, r.stderr
    assert "ERR" in r.stdout and "pip install 'rgbd-reloc[openvino]'" in r.stdout and "global-depth.onnx" in r.stdout
    if _has_openvino():
        junk = tmp_path / "junk.onnx"
        junk.write_bytes(b"not a model")
        with pytest.raises(ModelError, match="junk.onnx"):
            OnnxModel(junk, backend="openvino")


def test_models_command_without_torch_skips_the_torch_rows(hard_query, tmp_path):
    out = tmp_path / "r.json"
    r = run_blocked(("torch",), f"""
        from rgbd_reloc.runtime.cli.bench import main
        rc = main(["models", {str(hard_query)!r}, "--runs", "1", "--limit", "1", "--warmup", "0",
                   "--networks", "global-depth", "--precisions", "fp32", "--threads", "1",
                   "--backends", "onnxruntime,torch,opencv", "--opencv", "orb", "--json", {str(out)!r}])
        assert rc == 0
        assert "torch" not in sys.modules
    """)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert any("torch eager rows skipped" in n for n in res["notes"])
    assert {(x["network"], x["backend"]) for x in res["rows"]} == {("global-depth", "onnxruntime"), ("orb", "opencv")}
    assert "Note: torch eager rows skipped" in r.stdout


def test_ratios_are_baseline_over_variant():
    rows = [{"network": "xfeat", "stage": "network", "backend": b, "precision": p, "threads": 1, "median_ms": ms}
            for b, p, ms in (("onnxruntime", "fp32", 20.0), ("torch", "fp32", 50.0), ("onnxruntime", "int8", 10.0),
                             ("openvino", "fp32", 16.0))]
    (r,) = compute_ratios(rows, [1])
    assert r["ort_fp32_over_torch"] == 2.5 and r["ort_int8_over_ort_fp32"] == 2.0
    assert r["openvino_over_ort_fp32"] == 1.25 and r["ort_fp16_over_ort_fp32"] is None
    assert resolve_threads("1,0,1")[0] == 1 and len(resolve_threads("1,0,1")) <= 2
