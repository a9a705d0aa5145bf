"""User-facing errors: printed as one line by the CLI, never a traceback."""


class UserError(Exception):
    """Bad input from a user (flag, file, datagram source...). The message is one line."""
