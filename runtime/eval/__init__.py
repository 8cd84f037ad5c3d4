"""Metrics against ground truth and pictures."""
