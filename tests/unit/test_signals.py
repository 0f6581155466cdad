"""graceful_stop: which signals stop a command, and a SIGHUP that nohup asked to ignore."""

import os
import signal
import time
from collections.abc import Iterator

import pytest

from deploy.job.process.signals import StopRequest, graceful_stop

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="no SIGHUP on this platform")


@pytest.fixture
def sighup_as() -> Iterator:
    """Sets SIGHUP's disposition for a test and puts pytest's own back after it."""
    before = signal.getsignal(signal.SIGHUP)
    yield lambda handler: signal.signal(signal.SIGHUP, handler)
    signal.signal(signal.SIGHUP, before)


def hang_up(stop: StopRequest, wait_s: float = 1.0) -> None:
    """SIGHUP to this process; returns once its handler ran (a stop request set) or after wait_s."""
    os.kill(os.getpid(), signal.SIGHUP)
    deadline = time.monotonic() + wait_s
    while not stop.is_set() and time.monotonic() < deadline:
        time.sleep(0.01)


def test_a_hang_up_stops_a_command_started_with_sighup_at_its_default(sighup_as):
    sighup_as(signal.SIG_DFL)
    with graceful_stop() as stop:
        hang_up(stop)
        assert stop.is_set() and stop.signal_name == "SIGHUP"
    assert signal.getsignal(signal.SIGHUP) == signal.SIG_DFL  # given back as it was


def test_under_nohup_a_hang_up_is_still_ignored_and_the_other_signals_are_taken(sighup_as):
    sighup_as(signal.SIG_IGN)  # what nohup(1) does before it runs the command
    with graceful_stop() as stop:
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) == stop._on_signal
        hang_up(stop, wait_s=0.2)
        assert not stop.is_set()
        # ray.init puts its own SIGTERM handler in: taking the signals back does not take SIGHUP.
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        stop.reinstall()
        assert signal.getsignal(signal.SIGTERM) == stop._on_signal
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
    assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
