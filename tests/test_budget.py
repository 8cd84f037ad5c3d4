"""The per-frame time budget (``budget_ms``) and the map's local-feature resolution (``max_side``),
on the embedded demo scene: both need nothing beside the project."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from rgbd_reloc.runtime import InputError, Localizer, LocalizerConfig, build_map, load_map, open_frames
from rgbd_reloc.runtime.cli.run import main as run_main
from rgbd_reloc.runtime.core.budget import BudgetExceeded, Deadline
from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
from rgbd_reloc.runtime.features.factory import make_local_extractor
from rgbd_reloc.runtime.io.demo import demo_dir
from tolerances import SUCCESS_DEG, SUCCESS_M


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    root = demo_dir()
    base = tmp_path_factory.mktemp("budget")
    full = build_map(root / "map", base / "full.map", features="xfeat", global_desc="hybrid")
    half = build_map(root / "map", base / "half.map", features="xfeat", global_desc="hybrid", max_side=160)
    return open_frames(root / "query"), full, half


def _good(res, fr) -> bool:
    return bool(res.ok and translation_error(res.pose, fr.pose) < SUCCESS_M
                and rotation_error_deg(res.pose, fr.pose) < SUCCESS_DEG)


def test_deadline_raises_once_spent():
    d = Deadline(5.0)
    d.check("anything")                              # not yet spent
    time.sleep(0.01)
    assert d.passed()
    with pytest.raises(BudgetExceeded, match=r"budget \(5 ms\) spent after \d+ ms, before the next step") as e:
        d.check("the next step")
    assert e.value.stage == "the next step" and e.value.spent_ms >= 5.0
    assert not Deadline(None).passed() and not Deadline(0).passed()     # no budget


def test_budget_is_checked_in_the_config_and_on_the_command_line(tmp_path):
    from rgbd_reloc.runtime.config import BUDGET_MS
    assert LocalizerConfig().budget_ms == BUDGET_MS and BUDGET_MS > 0       # bounded by default
    assert LocalizerConfig(budget_ms=0).budget_ms is None
    assert LocalizerConfig(budget_ms="80").budget_ms == 80.0
    for bad in (-1, float("nan"), float("inf")):
        with pytest.raises(InputError, match="budget_ms"):
            LocalizerConfig(budget_ms=bad)
    assert run_main(["--demo", "--budget-ms", "-3"]) == 2


def test_a_spent_budget_ends_every_frame_not_localized(demo):
    """A budget below what any frame takes: each frame stops at the first stage boundary, says so,
    and reports no pose; the same localizer without a budget localizes them."""
    queries, full, _ = demo
    tight = Localizer.from_map(full, budget_ms=0.001)
    free = Localizer.from_map(full, budget_ms=None)
    try:
        for fr in list(queries)[:4]:
            r = tight.localize_frame(fr)
            assert not r.ok and r.status == "not_localized" and r.pose is None
            assert r.reason.startswith("budget (0 ms) spent after") and r.decision["budget_stage"] == "retrieval"
            assert _good(free.localize_frame(fr), fr)
    finally:
        tight.close()
        free.close()


def test_a_budget_stops_the_depth_only_fallback_between_its_icp_runs(demo):
    """Without colour the pose rests on the depth-only fallback, the longest stage: a budget that
    ends inside it stops it at the next ICP run, and the frame takes not much more than the budget."""
    queries, full, _ = demo
    fr = list(queries)[2]
    color, depth = fr.rgbd()
    black = np.zeros_like(color)
    free = Localizer.from_map(full, parallel=False, budget_ms=None)
    r0 = free.localize(black, depth, fr.intrinsics)
    assert r0.method == "icp" and r0.timings["pose.icp"] > 0, r0.reason
    t_fallback = r0.timings["total"] - r0.timings["pose.icp"]
    budget = t_fallback + 0.3 * r0.timings["pose.icp"]
    cut = Localizer.from_map(full, parallel=False, budget_ms=budget)
    r1 = cut.localize(black, depth, fr.intrinsics)
    if r1.reason.startswith("budget"):
        assert "depth-only" in r1.decision["budget_stage"]
        assert not r1.ok and r1.timings["total"] < r0.timings["total"]
    else:                           # this run's stages were faster than the first's: the whole fallback fit
        assert r1.method == "icp" and r1.timings["total"] <= budget * 1.5


def test_a_generous_budget_changes_no_answer(demo):
    queries, full, _ = demo
    a = Localizer.from_map(full, parallel=False, budget_ms=0)          # no budget
    b = Localizer.from_map(full, parallel=False, budget_ms=60_000)
    for fr in list(queries)[:4]:
        ra, rb = a.localize_frame(fr), b.localize_frame(fr)
        assert ra.ok == rb.ok and ra.retrieved == rb.retrieved and ra.inliers == rb.inliers
        np.testing.assert_allclose(rb.pose, ra.pose, atol=1e-9)


def test_local_features_at_a_map_s_resolution(demo):
    """A map built with max_side=160 records it; its queries are seen at that size, and the
    keypoints still come back in the frame's own pixels."""
    queries, full, half = demo
    h = load_map(half).header["features"]
    assert h["max_side"] == 160 and load_map(full).header["features"]["max_side"] is None
    fr = list(queries)[0]
    color = fr.color()
    small = make_local_extractor("xfeat", max_features=2000, max_side=160)(color)
    whole = make_local_extractor("xfeat", max_features=2000)(color)
    assert 0 < len(small) < len(whole)
    H, W = color.shape[:2]
    kp = small.keypoints
    assert kp[:, 0].max() > 0.75 * W and kp[:, 1].max() > 0.75 * H        # spread over the whole frame
    assert kp.min() >= -0.5 and kp[:, 0].max() <= W - 0.5 and kp[:, 1].max() <= H - 0.5
    loc = Localizer.from_map(half)
    try:
        assert loc.extractor.max_side == 160 and "160 px" in loc.describe_runtime()
        good = sum(_good(loc.localize_frame(q), q) for q in queries)
        assert good >= 0.7 * len(queries), good
    finally:
        loc.close()
    with pytest.raises(InputError, match="max_side is for the learned"):
        make_local_extractor("orb", max_side=160)


def test_reloc_run_prints_the_engine_and_writes_budget_reasons(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_main(["--demo", "--out", str(out), "--budget-ms", "0.001"]) == 0
    err = capsys.readouterr()
    assert "engine " in err.err + err.out and "budget 0.001 ms per frame" in err.err + err.out
    recs = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert recs and all(r["status"] == "not_localized" and r["reason"].startswith("budget") for r in recs)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["not_localized_reasons"] == {"budget": len(recs)}


def test_cpu_model_names_the_simd_flags():
    from rgbd_reloc.runtime.core.cpu import SIMD_FLAGS, cpu_flags, cpu_model
    flags = cpu_flags()
    assert set(flags) <= set(SIMD_FLAGS)
    line = cpu_model()
    assert " cores, " in line and all(f in line for f in flags)
    if open("/proc/cpuinfo").read().count(" avx2"):
        assert "avx2" in flags
