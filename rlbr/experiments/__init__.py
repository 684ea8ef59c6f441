"""Experiments at scale: sweep grids and their executors (sweep.py), report tables (report.py) and
figures (plots.py)."""
