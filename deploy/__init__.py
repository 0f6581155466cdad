"""Wiring and launch: the CLI, the Ray topology, configs, cluster manifests."""
