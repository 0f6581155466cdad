"""The 4x3 grid world's published answers, which the planning code and `qfleet plan` must reproduce."""


def by_cell(*rows: list) -> dict:
    """A table of the 4x3 world's cells {(x, y): value}, written as the world is drawn: the top row (y = 3)
    first, x = 1 to 4 left to right. None: no entry (the wall at (2, 2), a terminal cell)."""
    return {(x, len(rows) - i): v for i, row in enumerate(rows) for x, v in enumerate(row, start=1) if v is not None}


# The course's published value-iteration result (gamma 0.9, noise 0.2, living reward 0), 2 decimals.
BERKELEY_V = by_cell(
    [0.64, 0.74, 0.85, 1.00],
    [0.57, None, 0.57, -1.00],
    [0.49, 0.43, 0.48, 0.28],
)
# Russell & Norvig's 4x3 world (gamma 1, living reward -0.04): utilities to 3 decimals, and the policy.
AIMA_U = by_cell(
    [0.812, 0.868, 0.918, None],
    [0.762, None, 0.660, None],
    [0.705, 0.655, 0.611, 0.388],
)
AIMA_POLICY = by_cell(
    ["E", "E", "E", None],
    ["N", None, "N", None],
    ["N", "W", "W", "W"],
)
