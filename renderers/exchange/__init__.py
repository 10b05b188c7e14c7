"""File formats of scans, one module per format: ``obj`` (Wavefront OBJ meshes), ``maps`` (UV-space texture
maps); for ``datagen scan import``: ``mtl`` (OBJ + MTL), ``textures`` (JPEG/PNG/TIFF/EXR), ``gltf``,
``vertex_colours`` (PLY/OBJ without UVs), all producing the record of ``source``.
They raise :class:`ScanFormatError` naming the file, what is wrong and the fix."""


class ScanFormatError(ValueError):
    """A malformed scan folder or file; the message names the file and what is wrong."""
