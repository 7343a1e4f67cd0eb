"""The exception types the CLI turns into a one-line message and a non-zero exit."""


class VitrinaError(Exception):
    """A user-facing failure: bad input, missing files, an impossible request. One actionable line."""


class DatasetError(VitrinaError, ValueError):
    """A dataset (or an image of one) is missing, malformed or inconsistent. The message is one actionable line."""
