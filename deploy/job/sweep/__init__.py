"""Sweeps: whole jobs as trials of Ray Tune, and the search space they draw from."""
