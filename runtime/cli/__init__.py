"""Thin command-line layers over the runtime's functions."""
