"""The one exception type meant for users: the CLI prints it as one line, exit 2."""


class VLPError(Exception):
    """A user-facing error. The message names the file, table, token and field."""
