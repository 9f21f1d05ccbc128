"""Fixtures of the reader tests: recordings written by independent writers (tests/worlds.py)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

import worlds


@pytest.fixture(scope="session")
def factory() -> SimpleNamespace:
    """The recording builders of tests/worlds.py under the names the reader tests use."""
    return SimpleNamespace(
        T0=worlds.RECORDING_T0,
        DT=worlds.RECORDING_DT,
        make_clouds=worlds.recording_clouds,
        scan_poses=worlds.recording_poses,
        write_rosbags_rosbag2=worlds.write_rosbags_rosbag2,
        write_ros1=worlds.write_rosbags_ros1,
        write_mcap_lib=worlds.write_mcap_lib,
        _pc2_msg=worlds.pointcloud2_msg,
    )
