"""Benchmarks: each prints one JSON object (see BENCHMARKS.md for recorded figures)."""
