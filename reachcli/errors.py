"""The exceptions the CLI turns into a one-line message and a non-zero exit."""


class ReachError(Exception):
    """A user-facing error: bad input, a missing or mismatched artifact, a value out of range."""


class ArgumentError(ReachError):
    """A bad argument of a stage function, by its parameter name; the CLI says which flag gave it."""

    def __init__(self, arg: str, message: str) -> None:
        self.arg, self.message = arg, message
        super().__init__(f"{arg} {message}")
