"""What a job raises to the CLI: its message is the one line the user sees."""


class JobError(RuntimeError):
    """A component failed in a way the job cannot recover from (the message says which)."""


class ResourceError(RuntimeError):
    """The job asks for what this machine or Ray cluster does not have (a GPU)."""


class InputError(RuntimeError):
    """Something the user must change, found only once Ray started (an env
    the workers cannot import): the CLI exits 2, as for a bad config."""
