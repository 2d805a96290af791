"""Exit codes of the ``cosim`` command, defined once.

An interrupted run exits with 128 + the signal's number, the shell's convention for a process
a signal ended, so ``timeout``, systemd or SLURM read the cause as they would had the signal
killed it; but the run has finished its folder first (cosim.interrupts).
"""

EXIT_OK = 0             # the run (or every run of a sweep) completed
EXIT_FAILED = 1         # a flight failed (crash, stall), a run hit an error, a replay differs
EXIT_BAD_INPUT = 2      # bad input: scenario, sweep file, overrides, flags, folders
EXIT_INTERRUPTED = 130  # interrupted by Ctrl-C: 128 + SIGINT
EXIT_HANGUP = 129       # interrupted by SIGHUP (a closed terminal): 128 + SIGHUP
EXIT_TERMINATED = 143   # interrupted by SIGTERM (timeout, systemd, docker stop): 128 + SIGTERM
EXIT_PIPE = 141         # stdout's reader went away (`cosim list | head`): 128 + SIGPIPE
