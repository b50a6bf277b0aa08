"""The one exception type for data problems the user can fix (missing folders, bad files)."""


class DatasetError(RuntimeError):
    """A data set, image or list file is missing or unusable; the message says what to do."""
