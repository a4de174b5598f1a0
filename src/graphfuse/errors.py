"""The one error type users see: its message is a single line naming what went wrong and where."""


class GraphfuseError(Exception):
    """A user-facing error (bad input, bad config, bad bag). The CLI prints it on one line and exits non-zero."""

    exit_code = 2
