"""The exception types the CLI turns into a one-line message and a non-zero exit."""


class VitrinaError(Exception):
    """A user-facing failure: bad input, missing files, an impossible request. One actionable line."""


class CaptureError(VitrinaError):
    """A capture (photos or a video) cannot become a scene. The message is one line that says what to do."""


class DatasetError(VitrinaError, ValueError):
    """A dataset (or an image of one) is missing, malformed or inconsistent. The message is one actionable line."""
