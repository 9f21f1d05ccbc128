"""Composition-based augmentation: pseudo multi-session training samples from one session.

:mod:`.templates` holds the objects that are pasted; :mod:`.compose` places them into a scan
(positive changes) and into the map (negative changes); :mod:`.occlusion` decides what a sensor
would have seen; :mod:`.dataset` is the file format; :mod:`.pipeline` drives a whole session.
"""
