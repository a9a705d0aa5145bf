"""Benchmarks printing figures (never timed unit tests). See `uavbridge bench --help`."""
