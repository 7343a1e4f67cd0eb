"""The one exception type the CLI turns into a one-line message and a non-zero exit."""


class VitrinaError(Exception):
    """A user-facing failure: bad input, missing files, an impossible request. One actionable line."""
