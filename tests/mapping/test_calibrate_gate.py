"""The per-map gate choice (``mapping.calibrate._choose_gate``): stricter only where the held-out
attempts show wrong poses passing, and never up to the correct attempts' edge (``GATE_MARGIN``)."""
from __future__ import annotations

from rgbd_reloc.runtime.mapping.calibrate import GATE_MARGIN, _choose_gate
from rgbd_reloc.runtime.pose.config import PoseConfig


def _kabsch(fitness: float, violation: float = 0.0) -> dict:
    return {"min_inliers": 200, "min_inlier_ratio": 0.8, "spread": 1.0, "rmse": 0.005, "kf_distance": 0.1,
            "kf_angle": 5.0, "min_depth_fitness": fitness, "max_depth_violation": violation}


def _choose(correct: list[dict], wrong: list[dict]) -> dict:
    conf = PoseConfig()
    attempts = [("kabsch", ev, True) for ev in correct] + [("kabsch", ev, False) for ev in wrong]
    return _choose_gate(attempts, conf)["kabsch"]


def test_a_threshold_is_tightened_where_the_correct_attempts_clear_it_by_the_margin():
    conf = PoseConfig()
    correct = [_kabsch(f) for f in (0.90, 0.93, 0.97, 0.99)]
    got = _choose(correct, [_kabsch(0.38)])               # a wrong pose just above the shipped 0.35
    assert got["multipliers"] == {"min_depth_fitness": 1.15}
    assert got["chosen"] == {"correct": 4, "wrong": 0} and got["shipped"] == {"correct": 4, "wrong": 1}
    assert 0.90 >= GATE_MARGIN * conf.min_depth_fitness * 1.15


def test_no_threshold_is_moved_up_to_the_correct_attempts_edge():
    # the weakest correct attempt at 0.6: a bound of 0.56 (x1.6) would keep the wrong 0.52 out and
    # every held-out correct attempt in, but leave a correct query at 0.5 outside (queries meet
    # their keyframes from farther away than held-out keyframes do)
    correct = [_kabsch(f) for f in (0.60, 0.90, 0.95, 0.99)]
    got = _choose(correct, [_kabsch(0.52)])
    assert got["multipliers"] == {} and got["chosen"] == {"correct": 4, "wrong": 1}


def test_a_maximum_keeps_the_margin_above_the_correct_attempts():
    conf = PoseConfig()
    correct = [_kabsch(0.95, v) for v in (0.0, 0.01, 0.02, 0.025)]
    got = _choose(correct, [_kabsch(0.95, 0.07)])          # wrong, under the shipped 0.08
    # x0.75 (0.06) keeps it out and stays above 2 x 0.025; x0.5 (0.04) would not
    assert got["multipliers"] == {"max_depth_violation": 0.75}
    assert conf.max_depth_violation * 0.75 >= GATE_MARGIN * 0.025


def test_the_depth_only_constraint_needs_no_margin():
    """The constraint is the query's own geometry (not its distance from the keyframes): a bound
    the correct attempts pass, though not by GATE_MARGIN, may be taken to keep a wrong one out."""
    conf = PoseConfig()

    def icp(constraint: float) -> dict:
        return {"min_fitness": 0.9, "max_rmse": 0.002, "max_violation": 0.0, "min_constraint": constraint,
                "constraint_rot": 1.0, "min_rival_margin": 0.5}

    correct = [icp(c) for c in (0.05, 0.08, 0.1, 0.2)]
    attempts = [("icp", ev, True) for ev in correct] + [("icp", icp(0.035), False)]
    got = _choose_gate(attempts, conf)["icp"]
    assert got["multipliers"] == {"min_constraint": 1.5} and got["chosen"] == {"correct": 4, "wrong": 0}
    assert 0.05 < GATE_MARGIN * conf.icp.min_constraint * 1.5
