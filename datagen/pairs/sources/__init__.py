"""Per-source executors: ``produce(item, context, stage_dir) -> record`` writing files into ``stage_dir``.

A record is a JSON-able dict with ``files`` (logical name → file name inside the stage dir)
plus ``alignment`` (3x3, raw pixel → aligned pixel), ``landmarks`` (68x2 aligned px or None)
and any source-specific fields.
"""
