"""Synthetic RGB-D scenes: textured rooms rendered with exact depth and poses."""
