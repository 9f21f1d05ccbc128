"""A see-through mesh fence (thin wires, most rays pass) stays in the map while a walker leaves.

Its pieces are tracked, seem to slide as the view changes, and later rays pass through where
they were about as often as not, so neither the motion rule nor the free-space votes tell them
from a mover: the thin-track rule (a thin track moved only if where it was is clearly free) and
the larger free share asked of the far votes do.
"""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.mapping.tracking import EvidenceConfig, SegmentConfig, TrackingConfig
from worlds import NO_REMOVAL, Box, Scene, built_maps, count_in_box, session

KW = {"beams": 32, "fov": (-25.0, 15.0), "azimuths": 900}
FENCE_LO = np.array([-6.1, 5.9, 0.3])
FENCE_HI = np.array([6.3, 6.1, 2.2])
WALK_LO = np.array([-3.0, -4.3, 0.3])
WALK_HI = np.array([6.0, -3.7, 1.8])


def _fence(x0: float, y: float, length: float) -> list[Box]:
    """A panel like the simulator's: 1.2 cm wires every 0.3 m and at 0.7 / 1.4 m, a top tube."""
    wires = [Box((x0 + k * 0.3, y, 0.1), (0.012, 0.012, 2.0)) for k in range(int(length / 0.3) + 1)]
    wires += [Box((x0 + length / 2, y, z), (length, 0.012, 0.012)) for z in (0.7, 1.4)]
    return [*wires, Box((x0 + length / 2, y, 2.1), (length, 0.04, 0.04))]


@pytest.mark.slow
def test_mesh_fence_stays_and_walker_leaves(tmp_path):
    walker = Box((-2.0, -4.0, 0.0), (0.5, 0.5, 1.7), (1.3, 0.0, 0.0), 251)
    wall = Box((0.0, 12.0, 0.0), (40.0, 1.0, 3.0))
    boxes = [*_fence(-6.0, 6.0, 4.0), *_fence(-1.9, 6.0, 4.0), *_fence(2.2, 6.0, 4.0), wall, walker]
    path = np.stack([np.linspace(-3.0, 3.0, 60), np.zeros(60)], axis=1)
    scans = session(Scene(boxes), path, **KW)
    # the rules before the fence fix
    old = TrackingConfig(segment=SegmentConfig(thin_side=0), evidence=EvidenceConfig(far_free_share=0.3))
    m = built_maps(scans, tmp_path, none=NO_REMOVAL, new=TrackingConfig(), old=old)
    new_map, old_map, raw = m["new"], m["old"], m["none"]
    fence_raw = count_in_box(raw, FENCE_LO, FENCE_HI)
    assert fence_raw > 1000
    # Without the rules the fence's pieces are judged movers and leave (60 of 2,396 map points
    # kept when this was written); with them 937 stay (the rest are mostly points that later
    # rays saw through, as they do through a mesh).
    assert count_in_box(old_map, FENCE_LO, FENCE_HI) < 0.1 * fence_raw
    assert count_in_box(new_map, FENCE_LO, FENCE_HI) > 0.3 * fence_raw
    assert count_in_box(raw, WALK_LO, WALK_HI) > 300
    assert count_in_box(new_map, WALK_LO, WALK_HI) <= 0.02 * count_in_box(raw, WALK_LO, WALK_HI)
