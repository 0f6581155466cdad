"""Process hygiene of a job: signals, the session record and its reaper, watched threads. No Ray."""
