"""Benchmark programs behind ``microinspect bench``: each prints a table and one JSON line."""
