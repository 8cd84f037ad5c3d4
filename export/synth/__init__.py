"""Synthetic RGB-D scenes: textured rooms rendered with exact depth and poses.

``render_scene(out_dir, seed=0, conf="default", **overrides)`` writes ``out_dir/map`` and
``out_dir/query`` (``query2`` ...) as native frame directories; ``build_scene(seed, conf)`` gives
the same scene in memory (``SynthScene.frames("map")`` yields colour, depth, T_wc);
``render_suite(out)`` the generalization suite (``suite``). See docs/synth.md and ``reloc-synth --help``.
"""
from .scene import CONFS, SceneConfig, SynthScene, build_scene, make_config, render_scene
from .suite import render_suite

__all__ = ["CONFS", "SceneConfig", "SynthScene", "build_scene", "make_config", "render_scene", "render_suite"]
