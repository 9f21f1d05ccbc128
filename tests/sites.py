"""What a ``track`` site holds, compared across runs: the track and batch tests share it.

``site_outputs(site)``: every file of the site by name, with the content that must not depend on
how the run went (stopped and resumed, in-process or on Ray): the maps' and the runs' map bytes,
free spaces and history by their arrays, the manifest without its timings, the report; pictures
by being there (matplotlib draws them). A run's bag, run.json and frames.csv hold timings and are
left out.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np

__all__ = ["site_outputs"]


def site_outputs(site: Path) -> dict[str, str]:
    """See the module docstring."""
    out: dict[str, str] = {}
    for path in sorted(site.rglob("*")):
        name = path.relative_to(site).as_posix()
        if not path.is_file() or ("/" in name and not name.endswith((".pcd", ".free.npz"))):
            continue
        if path.suffix == ".npz":
            out[name] = _npz_digest(path)
        elif path.name == "site.json":
            out[name] = _manifest(path)
        elif path.suffix == ".png":
            out[name] = "png"
        else:
            out[name] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def _npz_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with np.load(path, allow_pickle=False) as z:
        for name in sorted(z.files):
            digest.update(name.encode())
            buf = io.BytesIO()
            np.save(buf, z[name], allow_pickle=False)
            digest.update(buf.getvalue())
    return digest.hexdigest()


def _manifest(path: Path) -> str:
    data = json.loads(path.read_text())
    for s in data["sessions"]:  # how long each step took differs from run to run
        s["stats"] = {k: v for k, v in s["stats"].items() if not k.startswith("seconds")}
    return json.dumps(data, sort_keys=True)
