"""The one exception type that the command line turns into a single error line."""


class RlbrError(ValueError):
    """Bad input from the user or the environment: reported as one line, exit code 2."""
