"""build-map: streaming voxel accumulation, high-dynamic removal methods (a registry: tracking,
dufomap, none), the object database, and ``build_map`` itself (``chamelion_cli.mapping.build``)."""
