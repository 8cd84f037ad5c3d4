"""The map's own gate multipliers (calibrated at build time) applied to a pose configuration."""
from __future__ import annotations

from dataclasses import replace


def gate_multipliers(header: dict) -> dict:
    """The map's gate multipliers by method ({} when the map's gate was not calibrated)."""
    g = header.get("pose_gate") or {}
    if not g.get("calibrated"):
        return {}
    return {m: v.get("multipliers", {}) for m, v in (g.get("methods") or {}).items()}


def apply_gate(conf, mults: dict):
    """``conf`` with the map's gate multipliers applied (``gate_multipliers``)."""
    kab = mults.get("kabsch", {})
    icp = mults.get("icp", {})
    if kab:
        conf = replace(conf, **{k: getattr(conf, k) * v for k, v in kab.items()})
    if icp:
        conf = replace(conf, icp=replace(conf.icp, **{k: getattr(conf.icp, k) * v for k, v in icp.items()}))
    if "min_inliers" in kab:
        conf = replace(conf, min_inliers=int(round(conf.min_inliers)))
    return conf
