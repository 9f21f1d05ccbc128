"""``chamelion track``: one map of one place kept true over many sessions (the site directory).

:func:`track` builds the prior from the first session, then detects and updates the map with each
later one; :mod:`~chamelion_cli.track.site` holds the layout and the manifest,
:mod:`~chamelion_cli.track.history` when each map voxel appeared and went,
:mod:`~chamelion_cli.track.report` the timeline report and pictures.
"""

from chamelion_cli.track.pipeline import SessionInput, site_options, track

__all__ = ["SessionInput", "site_options", "track"]
