"""File formats of scans, one module per format: ``obj`` (Wavefront OBJ meshes), ``maps`` (UV-space texture
maps). They raise :class:`ScanFormatError` naming the file, what is wrong and the fix."""


class ScanFormatError(ValueError):
    """A malformed scan folder or file; the message names the file and what is wrong."""
