"""``chamelion batch``: many sites, each with its ordered sessions, through ``track`` side by side.

:mod:`~chamelion_cli.batch.manifest` reads and checks the TOML manifest,
:mod:`~chamelion_cli.batch.run` runs the sites (in this process, or one Ray task a site) and keeps
``OUTPUT/batch.json``, :mod:`~chamelion_cli.batch.board` shows each site's progress.
"""

from chamelion_cli.batch.manifest import BatchManifest, SiteSpec, read_batch_manifest
from chamelion_cli.batch.run import BatchResult, SitePlan, SiteResult, plan_batch, run_batch

__all__ = [
    "BatchManifest",
    "BatchResult",
    "SitePlan",
    "SiteResult",
    "SiteSpec",
    "plan_batch",
    "read_batch_manifest",
    "run_batch",
]
