"""The kinds of failure every command distinguishes (docs/design.md, "Exit codes")."""


class LitError(Exception):
    """Bad usage or unusable input: the CLI prints the message on one line and exits 2."""


class CheckFailed(Exception):
    """A check that ran and did not pass: the CLI exits 1."""


class LitBug(Exception):
    """LIT itself went wrong (for example the pruner's self-check failed): the CLI exits 3."""


def first_line(exc: BaseException, limit: int = 200) -> str:
    """An exception as one bounded line, for one-line error messages."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__[:limit]
    if lines[0].endswith(":") and len(lines) > 1:  # "Error(s) in loading state_dict for Net:" + the error itself
        return f"{lines[0]} {lines[1]}"[:limit]
    return lines[0][:limit]
