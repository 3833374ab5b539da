"""Ctrl-C and SIGTERM as a request to stop (``racon_warp.cli.signals.StopRequest``): the first
signal only sets a flag the loop reads, the second raises at once, a signal the process was
started with ignored stays ignored, and the handlers are put back afterwards."""

import signal

import pytest

from racon_warp.cli.signals import REPEAT_S, StopRequest


@pytest.mark.parametrize("first", [signal.SIGINT, signal.SIGTERM])
def test_the_first_signal_asks_the_second_insists(signals_as_at_a_terminal, first):
    """A repeat within REPEAT_S (a supervisor reaching a torchrun worker twice) is the same
    request; one later is the second, and raises."""
    now = [100.0]
    with StopRequest(clock=lambda: now[0]) as stop:
        assert stop.requested is None
        signal.raise_signal(first)  # no KeyboardInterrupt: a flag, read once a frame
        assert stop.requested == first.name
        now[0] += REPEAT_S  # the same request, delivered again
        signal.raise_signal(signal.SIGTERM)
        now[0] += 0.01
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)  # the loop did not come round: now
        assert stop.requested == first.name  # the first one's name is kept
    assert all(signal.getsignal(s) is handler for s, handler in signals_as_at_a_terminal.items())  # put back


def test_a_signal_ignored_at_the_start_stays_ignored(signals_as_at_a_terminal):
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with StopRequest() as stop:
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        signal.raise_signal(signal.SIGINT)
        assert stop.requested is None
        signal.raise_signal(signal.SIGTERM)  # kill still stops it
        assert stop.requested == "SIGTERM"
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def test_the_first_signal_says_what_happens_now(signals_as_at_a_terminal, capfd):
    """A training iteration may take a while: the first signal is answered at once on stderr, so
    that nobody presses Ctrl-C again (which would stop the run unsaved); later repeats say nothing."""
    with StopRequest(notice="the iteration in progress ends") as stop:
        signal.raise_signal(signal.SIGTERM)
        signal.raise_signal(signal.SIGTERM)  # within REPEAT_S: the same request
    assert stop.requested == "SIGTERM"
    assert capfd.readouterr().err == "\nracon: SIGTERM: the iteration in progress ends\n"
