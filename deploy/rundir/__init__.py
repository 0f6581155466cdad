"""A run directory's layout and formats: its files and their names, the claim
and lock, checkpoints, the best policy, and its copy on an object store.
Needs nothing of qfleet but common/."""
