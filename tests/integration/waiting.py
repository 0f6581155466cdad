"""Polling for the integration tests: a condition met in time, or the test fails saying what it waited for."""

import time

import pytest


def wait_until(predicate, timeout_s, what, poll_s=0.2):
    """predicate()'s first truthy value within timeout_s, polled every poll_s."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    pytest.fail(f"timed out waiting for {what}")
