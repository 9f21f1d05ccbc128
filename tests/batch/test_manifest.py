"""The batch manifest: what a good one reads as, and the one-line error of every kind of bad one."""

from __future__ import annotations

from pathlib import Path

import pytest

from chamelion_cli.batch import read_batch_manifest
from chamelion_cli.errors import InputError


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A manifest folder with recordings to name: two session folders, a bag file, a poses file."""
    for name in ("a", "b"):
        (tmp_path / "rec" / name).mkdir(parents=True)
    (tmp_path / "rec" / "c.bag").write_bytes(b"")
    (tmp_path / "rec" / "c.tum").write_text("")
    return tmp_path


def _write(folder: Path, text: str) -> Path:
    path = folder / "fleet.toml"
    path.write_text(text)
    return path


GOOD = """
output = "out"
method = "visibility"
hd_removal = "none"
opt = { tol_abs = 0.25, require_ray = true, h-res-deg = "0.5" }
topic = "/points"

[[site]]
name = "north"
sessions = ["rec/a", "rec/b"]

[[site]]
name = "yard"
voxel = 0.2
free-voxel = 0
map-frame = "world"
opt = ["tol_abs=0.3"]
pose-topic = "/odom"
sessions = [
  "rec/a",
  { path = "rec/c.bag", poses = "rec/c.tum", topic = "/velodyne", pose_topic = "/gps" },
]
"""


def test_a_manifest_reads_as_sites_with_their_options_and_absolute_sessions(folder):
    m = read_batch_manifest(_write(folder, GOOD))
    assert m.path == (folder / "fleet.toml").resolve()
    assert m.output == (folder / "out").resolve()
    north, yard = m.sites
    assert north.name == "north" and m.site_dir(north) == m.output / "north"
    # the shared options, as track's keywords; --opt values as the strings the command line passes
    assert north.options == {
        "method": "visibility",
        "hd_removal": "none",
        "detect_options": {"tol_abs": "0.25", "require_ray": "true", "h_res_deg": "0.5"},
    }
    assert [Path(s.path) for s in north.sessions] == [(folder / "rec" / n).resolve() for n in ("a", "b")]
    assert all(s.topic == "/points" and s.poses is None and s.pose_topic is None for s in north.sessions)
    # a site's own value replaces the shared one (opt too, whole)
    assert yard.options == {
        "method": "visibility",
        "hd_removal": "none",
        "detect_options": {"tol_abs": "0.3"},
        "voxel": 0.2,
        "free_voxel": 0.0,
        "map_frame": "world",
    }
    first, second = yard.sessions
    assert (first.topic, first.pose_topic, first.poses) == ("/points", "/odom", None)
    assert Path(second.path) == (folder / "rec" / "c.bag").resolve()
    assert Path(second.poses) == (folder / "rec" / "c.tum").resolve()
    assert (second.topic, second.pose_topic) == ("/velodyne", "/gps")


SITE = '[[site]]\nname = "north"\nsessions = ["rec/a"]\n'

# (manifest text, what the one error line must hold besides the manifest's path)
BAD = {
    "not toml": ('output = "out"\n[[site]\n', ["not valid TOML", "line 2"]),
    "no output": (SITE, ["no output root"]),
    "output not a string": ("output = 3\n" + SITE, ["output", "expected a non-empty string", "int 3"]),
    "no sites": ('output = "out"\n', ["no sites"]),
    "site not tables": ('output = "out"\nsite = "north"\n', ["site", "expected [[site]] tables"]),
    "unknown top key": ('output = "out"\nworkers = 2\n' + SITE, ["workers", "unknown key", "output, site"]),
    "key twice": (
        'output = "out"\nhd-removal = "none"\nhd_removal = "none"\n' + SITE,
        ["hd_removal", "twice"],
    ),
    "voxel a string": ('output = "out"\nvoxel = "0.1"\n' + SITE, ["voxel", "expected a number", "'0.1'"]),
    "voxel zero": ('output = "out"\nvoxel = 0\n' + SITE, ["voxel", "must be above 0"]),
    "free voxel negative": ('output = "out"\nfree-voxel = -1\n' + SITE, ["free-voxel", "at least 0"]),
    "unknown method": ('output = "out"\nmethod = "magic"\n' + SITE, ["unknown detection method 'magic'"]),
    "unknown option": ('output = "out"\nopt = { bogus = 1 }\n' + SITE, ["unknown option(s)", "bogus"]),
    "opt not a table": ('output = "out"\nopt = 3\n' + SITE, ["opt", "KEY = VALUE"]),
    "opt item": ('output = "out"\nopt = ["tol_abs"]\n' + SITE, ["opt", "'tol_abs'"]),
    "unknown removal": (
        'output = "out"\nhd-removal = "magic"\n' + SITE,
        ["hd-removal", "'magic'", "tracking"],
    ),
    "site without name": ('output = "out"\n[[site]]\nsessions = ["rec/a"]\n', ["site 1", "no name"]),
    "site name a path": (
        'output = "out"\n[[site]]\nname = "../x"\nsessions = ["rec/a"]\n',
        ["site '../x'", "name: "],
    ),
    "hidden site name": ('output = "out"\n[[site]]\nname = ".x"\nsessions = ["rec/a"]\n', ["'.x'"]),
    "record's name": (
        'output = "out"\n[[site]]\nname = "batch.json"\nsessions = ["rec/a"]\n',
        ["batch.json"],
    ),
    "duplicate names": ('output = "out"\n' + SITE + SITE.replace("north", "North"), ["duplicate", "'North'"]),
    "unknown site key": ('output = "out"\n' + SITE + "force = true\n", ["site 'north'", "force", "unknown"]),
    "site option wrong": ('output = "out"\n' + SITE + "voxel = true\n", ["site 'north'", "voxel", "bool"]),
    "site option method": ('output = "out"\n' + SITE + 'method = "magic"\n', ["site 'north'", "'magic'"]),
    "no sessions": ('output = "out"\n[[site]]\nname = "north"\n', ["site 'north'", "no sessions"]),
    "sessions not a list": (
        'output = "out"\n[[site]]\nname = "north"\nsessions = "rec/a"\n',
        ["site 'north'", "sessions", "expected a list"],
    ),
    "empty site": ('output = "out"\n[[site]]\nname = "north"\nsessions = []\n', ["site 'north'", "empty"]),
    "missing session": (
        'output = "out"\n[[site]]\nname = "north"\nsessions = ["rec/a", "rec/z"]\n',
        ["site 'north'", "sessions[1]", "path", "session not found", "rec/z"],
    ),
    "missing poses": (
        'output = "out"\n[[site]]\nname = "north"\nsessions = [{ path = "rec/a", poses = "rec/z.tum" }]\n',
        ["site 'north'", "sessions[0]", "poses", "poses file not found"],
    ),
    "session without path": (
        'output = "out"\n[[site]]\nname = "north"\nsessions = [{ poses = "rec/c.tum" }]\n',
        ["sessions[0]", "no path"],
    ),
    "session a number": (
        'output = "out"\n[[site]]\nname = "north"\nsessions = [3]\n',
        ["sessions[0]", "table"],
    ),
    "unknown session key": (
        'output = "out"\n[[site]]\nname = "north"\nsessions = [{ path = "rec/a", every = 2 }]\n',
        ["sessions[0]", "every", "unknown key"],
    ),
    "empty topic": ('output = "out"\n' + SITE + 'topic = ""\n', ["site 'north'", "topic", "non-empty"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_manifest_is_one_error_line_naming_the_manifest_the_site_and_the_key(folder, case):
    text, parts = BAD[case]
    path = _write(folder, text)
    with pytest.raises(InputError) as info:
        read_batch_manifest(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path)), message
    for part in parts:
        assert part in message, (part, message)


def test_shared_detector_options_are_checked_with_each_site_s_method(folder):
    text = 'output = "out"\nopt = { p_seen = 0.2 }\n' + SITE + 'method = "visibility"\n'
    (site,) = read_batch_manifest(_write(folder, text)).sites
    assert site.options == {"detect_options": {"p_seen": "0.2"}, "method": "visibility"}
    with pytest.raises(InputError, match="site 'south': unknown option"):
        read_batch_manifest(_write(folder, text + SITE.replace("north", "south") + 'method = "occupancy"\n'))


def test_a_missing_manifest_and_an_output_root_that_is_a_file(folder):
    with pytest.raises(InputError, match="batch manifest not found"):
        read_batch_manifest(folder / "none.toml")
    (folder / "out").write_text("")
    with pytest.raises(InputError, match="is a file, not a folder"):
        read_batch_manifest(_write(folder, 'output = "out"\n' + SITE))
