"""Everything that touches a file format (see docs/io.md).

- :mod:`.session`: ``open_session`` -- scans from any bag, MCAP, rosbag2 directory or scan folder.
- :mod:`.bags` (with its readers :mod:`.mcap_source`, :mod:`.rosbags_source`), :mod:`.folders`: the
  container readers behind it; :mod:`.poses`: pose sources.
- :mod:`.pointcloud2`, :mod:`.cdr`: PointCloud2 <-> numpy, and its CDR (de)serialization.
- :mod:`.bagwriter`: ``BagWriter`` for rosbag2 MCAP output; :mod:`.pcd`: PCD read/write.
- :mod:`.inspect`: what ``chamelion info`` reports.

Submodules are imported on use, so importing this package stays cheap.
"""
