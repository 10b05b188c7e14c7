"""NeRSemble-Scan: convert multi-view NeRSemble captures into relightable scans (docs/nersemble_scan.md).

Modules: ``reader`` (v2/v1 layouts, calibration, frames, metadata), ``select`` (subjects, sequence, neutral
frame), ``geometry`` (mesh cleaning, UVs, orientation), ``raycast`` (Mitsuba visibility), ``fusion`` (multi-view
texture fusion), ``shfit`` (global SH light + albedo), ``delight`` (per-view delighter plug-ins), ``maps``
(specular/normal defaults, upsampling), ``release`` (build, package, verify), ``synth`` (synthetic fixture),
``cli`` (the ``nersemble-scan`` console script).
"""
