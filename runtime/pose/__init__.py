"""The pose stage: matching, RANSAC-Kabsch, PnP, ICP and depth-only fallbacks, the gate."""
