"""The one error type for input qfleet refuses. More: docs/modules.md."""


class RefusedInput(ValueError):
    """Input that cannot be used; the message says which and why, in one line."""
