"""A map and its free space belong together: the free-space file names the map's bytes, detect
refuses one that names another map (or none), and a build-map killed at any point never leaves a
pair that detect uses without a word.

Every command runs as a child process, as a user runs it; build-map is killed with SIGKILL at the
pause points of :mod:`chamelion_cli.testhooks` (exactly between the two writes, before and after
them) and after a few fixed delays.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.errors import InputError
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.mapping.free_space import map_sha256, read_free_space
from chamelion_cli.testhooks import PAUSE_AT, PAUSE_FILE

CLI = [sys.executable, "-c", "from chamelion_cli.cli import main; main()"]
OLD_BUILD = ["--hd-removal", "none", "--voxel", "0.1"]
NEW_BUILD = ["--hd-removal", "none", "--voxel", "0.2", "--free-voxel", "0.4"]


def _world_points(box: bool) -> np.ndarray:
    """Map-frame surface points: a floor, a wall at x = 8 m and, with ``box``, a box on the floor."""
    g = np.arange(-8.0, 8.0, 0.25)
    floor = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    parts = [np.c_[floor, np.zeros(len(floor))]]
    h = np.arange(0.0, 3.0, 0.25)
    parts.append(np.stack(np.meshgrid([8.0], g, h, indexing="ij"), -1).reshape(-1, 3))
    if box:
        b = np.arange(0.0, 1.0, 0.1)
        parts.append(np.stack(np.meshgrid(3.0 + b, -1.0 + b, [1.0], indexing="ij"), -1).reshape(-1, 3))
    return np.concatenate(parts)


def _bag(path: Path, box: bool, xs: list[float]) -> None:
    """A session: one scan of the world per sensor position (x, 0, 1.8), identity rotation."""
    world = _world_points(box)
    with BagWriter(path) as bw:
        for i, x in enumerate(xs):
            pose = np.eye(4)
            pose[:3, 3] = (x, 0.0, 1.8)
            p = (world - pose[:3, 3]).astype(np.float32)
            stamp = (i + 1) * 100_000_000
            bw.write_pointcloud2("/lidar", stamp, "lidar", {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]})
            bw.write_odometry("/odom", stamp, "map", "lidar", pose)


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=120, env=env)


def _arrays(npz: Path) -> dict[str, np.ndarray]:
    with np.load(npz) as z:
        return {k: z[k] for k in z.files}


def _same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Sessions A and B, the pair build-map writes with OLD_BUILD and the one it writes with NEW_BUILD."""
    root = tmp_path_factory.mktemp("pairing")
    _bag(root / "a", False, [0.0, -1.0, -0.5])
    _bag(root / "b", True, [0.0, -0.5])
    pairs = {}
    for name, opts in (("old", OLD_BUILD), ("new", NEW_BUILD)):
        (root / name).mkdir()
        r = _cli("build-map", str(root / "a"), "-o", str(root / name / "prior.pcd"), *opts, "-q")
        assert r.returncode == 0, r.stderr
        pairs[name] = ((root / name / "prior.pcd").read_bytes(), _arrays(root / name / "prior.free.npz"))
    assert pairs["old"][0] != pairs["new"][0]
    return root, pairs


def _copy_old(world, dest: Path) -> Path:
    root, _ = world
    dest.mkdir()
    for f in ("prior.pcd", "prior.free.npz"):
        shutil.copy(root / "old" / f, dest / f)
    return dest / "prior.pcd"


def _detect(world, prior: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    root, _ = world
    return _cli("detect", str(root / "b"), "--map", str(prior), "-o", str(out), "--method", "occupancy",
                "-q", *extra)  # fmt: skip


def _refused(r: subprocess.CompletedProcess, out: Path, why: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("chamelion: error: ") and why in lines[0]
    assert not out.exists()


def test_detect_refuses_the_free_space_of_another_map(world, tmp_path):
    root, _ = world
    prior = tmp_path / "prior.pcd"
    shutil.copy(root / "new" / "prior.pcd", prior)
    shutil.copy(root / "old" / "prior.free.npz", tmp_path / "prior.free.npz")  # a stale pair
    r = _detect(world, prior, tmp_path / "run")
    _refused(r, tmp_path / "run", "belongs to another map")
    assert f"chamelion build-map SESSION -o {prior} --force" in r.stderr and "--no-free-space" in r.stderr
    # named explicitly it is refused all the same
    r = _detect(world, prior, tmp_path / "run", "--free-space", str(root / "old" / "prior.free.npz"))
    _refused(r, tmp_path / "run", "belongs to another map")
    # the way out the message names works, and so does the matching file
    assert _detect(world, prior, tmp_path / "off", "--no-free-space").returncode == 0
    r = _detect(world, prior, tmp_path / "own", "--free-space", str(root / "new" / "prior.free.npz"))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "own" / "run.json").read_text())["summary"]["free_space"] is not None


def test_detect_refuses_a_free_space_that_names_no_map(world, tmp_path):
    _, pairs = world
    prior = _copy_old(world, tmp_path / "m")
    # what an older chamelion wrote: the same arrays, without the map's hash
    old = {k: v for k, v in pairs["old"][1].items() if k != "map_sha256"}
    np.savez_compressed(tmp_path / "m" / "prior.free.npz", **old)
    r = _detect(world, prior, tmp_path / "run")
    _refused(r, tmp_path / "run", "does not name its map (written by an older chamelion)")
    assert "--force" in r.stderr and "--no-free-space" in r.stderr


def _truncated(src: Path, dest: Path) -> None:
    dest.write_bytes(src.read_bytes()[: src.stat().st_size // 2])


def _garbage(src: Path, dest: Path) -> None:
    data = bytearray(src.read_bytes())
    data[40:-30] = bytes(len(data) - 70)  # the members' data zeroed, the zip directory kept
    dest.write_bytes(bytes(data))


def _no_keys(src: Path, dest: Path) -> None:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dest, "w") as zout:
        for item in zin.infolist():
            if item.filename != "keys.npy":
                zout.writestr(item, zin.read(item))


@pytest.mark.parametrize("damage", [_truncated, _garbage, _no_keys])
def test_a_damaged_free_space_file_is_one_line_and_exit_2(world, tmp_path, damage):
    root, _ = world
    prior = _copy_old(world, tmp_path / "m")
    damage(root / "old" / "prior.free.npz", tmp_path / "m" / "prior.free.npz")
    r = _detect(world, prior, tmp_path / "run")
    _refused(r, tmp_path / "run", "cannot read free-space file")
    assert "--no-free-space" in r.stderr


def test_every_cut_and_every_flipped_byte_is_an_input_error(world, tmp_path):
    root, _ = world
    data = (root / "old" / "prior.free.npz").read_bytes()
    bad = tmp_path / "bad.free.npz"
    rng = np.random.default_rng(0)
    cases = [data[:n] for n in range(0, len(data), max(1, len(data) // 150))]
    for _ in range(150):
        flipped = bytearray(data)
        flipped[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        cases.append(bytes(flipped))
    refused = 0
    for case in cases:
        bad.write_bytes(case)
        try:
            read_free_space(bad, root / "old" / "prior.pcd")
        except InputError:
            refused += 1
        # any other exception fails the test; a flip in a byte nobody reads may still read fine
    assert refused >= len(cases) // 2


def _kill_build_map(world, prior: Path, point: str | None, delay: float, extra: list[str]) -> None:
    """Start build-map --force over the old pair; SIGKILL it at ``point`` (or after ``delay`` s)."""
    root, _ = world
    marker = prior.parent.parent / "paused"
    env = dict(os.environ)
    if point is not None:
        env[PAUSE_AT], env[PAUSE_FILE] = point, str(marker)
    args = ["build-map", str(root / "a"), "-o", str(prior), *NEW_BUILD, *extra, "--force", "-q"]
    proc = subprocess.Popen([*CLI, *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + (60.0 if point is not None else delay)
        while time.monotonic() < deadline and proc.poll() is None:
            if point is not None and marker.exists():
                break
            time.sleep(0.01)
        if point is not None:
            assert marker.exists(), "build-map did not reach the pause point"
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def _check_pair(world, prior: Path, out: Path, allow_temp: bool) -> str:
    """Each final name holds the whole old or the whole new file; detect uses a matching pair or
    refuses in one line. Returns which pair detect saw: old, new or refused."""
    _, pairs = world
    npz = prior.with_name("prior.free.npz")
    pcd_is = next(n for n in ("old", "new") if prior.read_bytes() == pairs[n][0])
    npz_is = None
    if npz.exists():
        npz_is = next(n for n in ("old", "new") if _same_arrays(_arrays(npz), pairs[n][1]))
    left = sorted(p.name for p in prior.parent.iterdir()) if not allow_temp else []
    assert left in ([], ["prior.free.npz", "prior.pcd"], ["prior.pcd"])
    r = _detect(world, prior, out)
    if npz_is is not None and npz_is != pcd_is:
        _refused(r, out, "belongs to another map")
        return "refused"
    assert r.returncode == 0, r.stderr
    used = json.loads((out / "run.json").read_text())["summary"]["free_space"]
    if npz_is is not None:
        assert used is not None and read_free_space(npz).map_sha256 == map_sha256(prior)
    return pcd_is


@pytest.mark.parametrize(
    ("point", "extra", "seen"),
    [
        ("build-map:before-writes", [], "old"),
        ("build-map:between-writes", [], "refused"),
        ("build-map:after-writes", [], "new"),
        ("build-map:between-writes", ["--free-voxel", "0"], "refused"),
    ],
)
def test_build_map_killed_at_a_write_never_leaves_a_pair_detect_uses(world, tmp_path, point, extra, seen):
    prior = _copy_old(world, tmp_path / "m")
    _kill_build_map(world, prior, point, 0.0, extra)
    assert _check_pair(world, prior, tmp_path / "run", allow_temp=False) == seen


@pytest.mark.parametrize("delay", [0.8, 2.0])
def test_build_map_killed_at_any_time_never_leaves_a_pair_detect_uses(world, tmp_path, delay):
    prior = _copy_old(world, tmp_path / "m")
    _kill_build_map(world, prior, None, delay, [])
    # a kill inside a write may leave that write's temporary file beside the outputs
    _check_pair(world, prior, tmp_path / "run", allow_temp=True)
