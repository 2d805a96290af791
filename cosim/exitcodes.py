"""Exit codes of the ``cosim`` command, defined once (shell conventions for 130 and 141)."""

EXIT_OK = 0             # the run (or every run of a sweep) completed
EXIT_FAILED = 1         # a flight failed (crash, stall), a run hit an error, a replay differs
EXIT_BAD_INPUT = 2      # bad input: scenario, sweep file, overrides, flags, folders
EXIT_INTERRUPTED = 130  # interrupted by Ctrl-C: 128 + SIGINT
EXIT_PIPE = 141         # stdout's reader went away (`cosim list | head`): 128 + SIGPIPE
