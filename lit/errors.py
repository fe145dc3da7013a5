"""The two kinds of failure every command distinguishes (see DESIGN.md, exit codes)."""


class LitError(Exception):
    """Bad usage or unusable input: the CLI prints the message on one line and exits 2."""


class CheckFailed(Exception):
    """A check that ran and did not pass: the CLI exits 1."""
