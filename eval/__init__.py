"""Sweeps, benchmarks and reports. Nothing in btfcompress imports this package."""
