"""The 4x3 grid world's published answers, which the planning code and `qfleet plan` must reproduce."""

# The course's published value-iteration result (gamma 0.9, noise 0.2, living reward 0), 2 decimals.
BERKELEY_V = {
    (1, 3): 0.64,
    (2, 3): 0.74,
    (3, 3): 0.85,
    (4, 3): 1.00,
    (1, 2): 0.57,
    (3, 2): 0.57,
    (4, 2): -1.00,
    (1, 1): 0.49,
    (2, 1): 0.43,
    (3, 1): 0.48,
    (4, 1): 0.28,
}
# Russell & Norvig's 4x3 world (gamma 1, living reward -0.04): utilities to 3 decimals, and the policy.
AIMA_U = {
    (1, 3): 0.812,
    (2, 3): 0.868,
    (3, 3): 0.918,
    (1, 2): 0.762,
    (3, 2): 0.660,
    (1, 1): 0.705,
    (2, 1): 0.655,
    (3, 1): 0.611,
    (4, 1): 0.388,
}
AIMA_POLICY = {
    (1, 3): "E",
    (2, 3): "E",
    (3, 3): "E",
    (1, 2): "N",
    (3, 2): "N",
    (1, 1): "N",
    (2, 1): "W",
    (3, 1): "W",
    (4, 1): "W",
}
