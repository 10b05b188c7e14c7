"""OLAT relighting: FaceOLAT reader, light rig, HDRI→light weights, batched relighting, synthetic subjects.

See docs/olat.md. Modules: ``reader`` (layout, light files, stacks), ``calibration`` (Metashape → OpenCV),
``rig`` (light directions), ``weights`` (HDRI → per-light weights), ``relight`` (torch matrix products,
albedo proxy), ``synth`` (analytic and Mitsuba subjects), ``cli`` (``datagen olat ...``).
"""
