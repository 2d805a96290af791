"""The suite's own signal dispositions, whoever starts it.

A shell starts a background job (`cmd &` without job control) with SIGINT and SIGQUIT ignored,
and `nohup` ignores SIGHUP. An ignored disposition is inherited by every `cosim run` the
tests start, which then rightly keeps it (a background job is not for Ctrl-C), and the tests
that send those signals would wait in vain. The suite restores the defaults once, first.
"""

from __future__ import annotations

import signal


def pytest_configure(config):
    for sig, default in ((signal.SIGINT, signal.default_int_handler),
                         (signal.SIGHUP, signal.SIG_DFL), (signal.SIGQUIT, signal.SIG_DFL)):
        if signal.getsignal(sig) == signal.SIG_IGN:
            signal.signal(sig, default)
