"""What a job raises to the CLI: its message is the one line the user sees.
A JobError is a failed run (exit 1); the others are refusals, RefusedInput
like every check of what the user gave (exit 2: deploy/cli/spine.py)."""

from common.errors import RefusedInput


class JobError(RuntimeError):
    """A component failed in a way the job cannot recover from (the message says which)."""


class ResourceError(RefusedInput):
    """The job asks for what this machine or Ray cluster does not have (a GPU)."""


class InputError(RefusedInput):
    """Something the user must change, found only once Ray started (an env
    the workers cannot import): the CLI exits 2, as for a bad config."""
