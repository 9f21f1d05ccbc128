"""Composition-based augmentation: pseudo multi-session training samples from one session.

:mod:`.compose` places database objects into a scan (positive changes) and into the map (negative
changes); :mod:`.occlusion` decides what a sensor would have seen; :mod:`.dataset` is the file
format; :mod:`.run` drives a whole session.
"""
