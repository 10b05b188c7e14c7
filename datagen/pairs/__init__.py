"""The training-pair engine: plans → work items → per-sample outputs → manifest.

- ``plan``: deterministic lists of work items (subjects × views × HDRI samples, splits).
- ``engine``: idempotent, resumable, sharded execution (process pool or Ray).
- ``sources``: one executor per source type (``scan``, ``olat``, ``analytic``).
- ``manifest``: the dataset manifest, card, contact sheet, verify/merge/stats.
"""
