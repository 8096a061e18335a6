"""The one exception the CLI turns into a one-line message and a non-zero exit."""


class ReachError(Exception):
    """A user-facing error: bad input, a missing or mismatched artifact, an unknown flag value."""
