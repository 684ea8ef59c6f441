"""Experiments at scale: sweep grids and their executors (sweep/), report tables (report.py) and
figures (plots.py)."""
