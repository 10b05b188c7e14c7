"""opendelight-datagen: the data engine for portrait delighting and relighting.

Kept free of heavy imports: ``import datagen`` must not pull in bpy or mitsuba.
"""

__version__ = "0.1.0"
