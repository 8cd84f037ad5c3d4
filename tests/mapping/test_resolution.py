"""The local features' resolution chosen per map on its own keyframes (mapping.resolution)."""
from __future__ import annotations

import pytest
from rgbd_reloc.runtime import Localizer, build_map, load_map, open_frames
from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
from rgbd_reloc.runtime.io.demo import demo_dir
from rgbd_reloc.runtime.mapping.resolution import AUTO_SIDE, candidate_side

MAP_IDX = range(0, 300, 6)      # 50 keyframes of the kitchen sequence
QUERY_IDX = range(3, 300, 20)   # 15 queries between them


def test_only_frames_larger_than_the_candidate_are_tried():
    assert candidate_side(640, 480) == AUTO_SIDE
    assert candidate_side(320, 240) is None and candidate_side(AUTO_SIDE, 360) is None


def test_a_small_frame_map_keeps_its_size(tmp_path):
    """The demo scene's 320x240 frames are no larger than the candidate: nothing is tried."""
    m = load_map(build_map(demo_dir() / "map", tmp_path / "demo.map", features="xfeat", global_desc="hybrid"))
    f = m.header["features"]
    assert f["max_side"] is None and f["side_choice"] is None


@pytest.fixture(scope="module")
def kitchen_auto(kitchen_dir, tmp_path_factory):
    src = open_frames(kitchen_dir)
    base = tmp_path_factory.mktemp("side")
    auto = build_map(src.with_indices(MAP_IDX), base / "auto.map", features="xfeat", calib_frames=10)
    full = build_map(src.with_indices(MAP_IDX), base / "full.map", features="xfeat", calib_frames=10, max_side=None)
    return src, auto, full


def test_the_kitchen_map_chooses_by_its_held_out_keyframes(kitchen_auto):
    """The choice follows its own rule, from counts of real held-out poses, and is recorded; a map
    built at the frames' size records that it tried nothing."""
    _, auto, full = kitchen_auto
    f = load_map(auto).header["features"]
    c = f["side_choice"]
    assert c["candidate"] == AUTO_SIDE and c["held_out"] >= 30
    # per pose configuration (the product's, the baseline) as recorded and darkened; most are found
    assert len(c["correct_full"]) == len(c["correct_small"]) == 4
    assert c["correct_full"][0] >= 0.8 * c["held_out"]
    # without depth (recorded, not decided on): two counts of at most the held-out keyframes
    assert len(c["correct_without_depth"]) == 2 and max(c["correct_without_depth"]) <= c["held_out"]
    expect = AUTO_SIDE if sum(c["correct_small"]) >= sum(c["correct_full"]) else None
    assert c["max_side"] == expect == f["max_side"]
    g = load_map(full).header["features"]
    assert g["max_side"] is None and g["side_choice"] is None
    if f["max_side"]:
        assert f["keypoints"] < g["keypoints"]          # fewer peaks at 480 px than at 640


def test_the_chosen_resolution_localizes_kitchen_queries_as_well(kitchen_auto):
    """Queries of a map whose features are seen smaller: no fewer correct poses than the map at the
    frames' size (the rule the choice promises), on real kitchen frames between the keyframes."""
    src, auto, full = kitchen_auto
    good = {}
    for name, path in (("auto", auto), ("full", full)):
        loc = Localizer.from_map(path, alpha="auto", budget_ms=None)
        try:
            res = [(loc.localize_frame(src[i]), src[i].pose) for i in QUERY_IDX]
        finally:
            loc.close()
        good[name] = sum(bool(r.ok and translation_error(r.pose, gt) < 0.05 and rotation_error_deg(r.pose, gt) < 5)
                         for r, gt in res)
    assert good["full"] >= 0.8 * len(QUERY_IDX)
    assert good["auto"] >= good["full"] - 1, good       # one query of 15: the choice is made on other frames


def test_a_map_too_small_to_tell_keeps_the_frames_size(kitchen_dir, tmp_path):
    """Fewer keyframes than the calibration needs: nothing is tried, and the header says why."""
    src = open_frames(kitchen_dir)
    m = load_map(build_map(src.with_indices(range(0, 120, 10)), tmp_path / "small.map", features="xfeat",
                           calib_frames=5))
    f = m.header["features"]
    assert f["max_side"] is None and f["side_choice"]["max_side"] is None
    assert "not tried" in f["side_choice"]["reason"]
