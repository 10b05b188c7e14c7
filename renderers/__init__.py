"""Scans, one scene description and its two backends (Blender Cycles, Mitsuba 3)."""
