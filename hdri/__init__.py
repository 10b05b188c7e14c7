"""The HDRI library: sphere math, validation, frequency classes, splits and the sampler.

Conventions: docs/conventions.md. Nothing here imports ``renderers``.
"""
