"""Optimisation: the TD loss and the Learner. Imports only common/."""
