"""The tolerances the tests share, each with why it is what it is (tests import it by name).

A figure asserted against one of these is a product bar or a numerical bound that several tests
hold; a bound particular to one test stays in that test, with its reason beside it.
"""
from __future__ import annotations

# The benchmark's success criterion (../shared/README.md): a pose within 5 cm and 5 degrees.
SUCCESS_M = 0.05
SUCCESS_DEG = 5.0

# An exported ONNX network against its torch twin on real frames (fp32): largest absolute
# difference of any output, and the smallest cosine between corresponding descriptors.
PARITY_MAX_ABS = 1e-4
PARITY_MIN_COSINE = 0.9999

# A vector the code L2-normalises, in float32.
UNIT_NORM_ATOL = 1e-5

# The same seeded computation twice (another thread layout, another process): the same pose up to
# float64 rounding.
SAME_POSE_ATOL = 1e-9


def within_success(T, T_gt) -> bool:
    """``T`` is within the success criterion of ``T_gt`` (both 4x4 camera-to-world)."""
    from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
    return translation_error(T, T_gt) < SUCCESS_M and rotation_error_deg(T, T_gt) < SUCCESS_DEG
