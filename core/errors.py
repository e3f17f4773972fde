"""Errors shared by every stage. The CLI turns any `ImlocError` into a one-line message."""


class ImlocError(Exception):
    """Base class: a problem with the user's input or files, reported without a traceback."""


class MapFormatError(ImlocError):
    """A map file is malformed, truncated, of an unknown version or fails a checksum."""


class DatasetError(ImlocError):
    """A dataset folder is missing files or holds inconsistent ones (the message names them)."""


class ModelError(ImlocError):
    """A models folder, manifest, ONNX graph or checkpoint is missing or does not match."""


class InputError(ImlocError):
    """A query image, camera or option is invalid."""
