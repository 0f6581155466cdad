"""Everything that turns the components into a service, in four rooms:
cli/ (the commands), job/ (a running job: the only code that imports ray),
rundir/ (a run directory's files) and tools/ (over finished runs). The
configs, cluster/ and k8s/ manifests and local-cluster.sh sit beside them."""
