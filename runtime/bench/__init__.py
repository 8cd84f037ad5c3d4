"""Benchmarks: latency, model variants, retrieval scale, the generalization suite."""
