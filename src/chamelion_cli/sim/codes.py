"""Codes shared by the world model (:mod:`~chamelion_cli.sim.world`) and the ray-casting kernels
(:mod:`~chamelion_cli.sim.raycast`): primitive kinds, the width of a primitive's parameter row,
and the hit codes that are not a primitive index.

A module of its own so that the world model can use them without importing numba. The kernels
are compiled with these values frozen in and cached on disk; numba's cache follows changes to
``raycast.py`` only, so after changing a value here clear ``sim/__pycache__``.
"""

from __future__ import annotations

__all__ = ["BOX", "GROUND", "MISS", "PARAM_WIDTH", "REV"]

BOX = 0  # oriented box; parameter row layout in the raycast module's docstring
REV = 1  # vertical solid of revolution (capped cylinder or cone frustum)
PARAM_WIDTH = 15  # float64 values per primitive row
GROUND = -2  # hit code of the ground height field
MISS = -1  # hit code of a ray that hits nothing within range
