"""Tools over finished runs: load a saved policy, evaluate it and record a
video, export it, list runs, plot them. They never import ray or deploy/job."""
