"""User-facing errors: the CLI prints their message on one line and exits with code 2."""


class UserError(Exception):
    """Bad input, a mismatched or corrupt file, or an impossible setting."""
