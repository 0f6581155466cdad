"""A running job: both runners (an embedded or cluster Ray, and --local), the
learner and evaluator hosts, the replay and weights clients over Ray,
placement, the monitor, signals and the reaper. The only code that imports ray."""
