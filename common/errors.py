"""The one error type for input qfleet refuses.

Every check of outside data (a config, a wire message, a snapshot, a
checkpoint, an env id) raises a subclass of `RefusedInput` with a one-line
message that names what was wrong; nothing it refuses changes any state.
The fuzz tests hold every decoder to that: any other exception is a bug.
"""


class RefusedInput(ValueError):
    """Input that cannot be used; the message says which and why, in one line."""
