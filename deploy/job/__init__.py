"""A running job. Here: its one life (run.py, over a `Job`), --local's job
(local.py), the monitor and the components' arguments. In rooms of their
own: deploy/job/ray/ (the Ray job, placement, Ray Serve: with sweeps the
only code that imports ray), deploy/job/process/ (signals, the session
record and its reaper, watched threads), deploy/job/sweep/ (Ray Tune)."""
