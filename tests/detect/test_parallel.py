"""detect --workers: the run directory of Ray workers is the single-process run's, faults included.

On the small simulated site scenario (20 scans, the shipped learned model, fused with visibility,
free-space gate on): the same session through 1 process and through 2 Ray workers must give the same
bag messages, the same map files and the same run.json apart from timings and the workers' record;
so must a run whose worker is killed (``ray.kill``) mid-run, and the re-run after a killed driver.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from chamelion_cli.cli import run  # noqa: E402
from chamelion_cli.detect.config import DetectConfig  # noqa: E402
from chamelion_cli.detect.parallel import KILL_WORKER_AT  # noqa: E402
from chamelion_cli.detect.pipeline import detect  # noqa: E402
from chamelion_cli.errors import ClusterError, InputError  # noqa: E402
from chamelion_cli.testhooks import PAUSE_AT, PAUSE_FILE  # noqa: E402

pytestmark = pytest.mark.slow

# run.json keys that may differ between runs of the same inputs: how long things took, where the
# run was written, and how many workers did it.
_TIMING = {"seconds", "stage_seconds", "scans_per_second", "run_dir"}


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance for the module (detect uses it as it finds it, and leaves it up)."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    yield
    ray.shutdown()


def _bag_digest(run_dir: Path) -> list[tuple[str, int, str]]:
    """Every message of the run bag: topic, log time and a hash of its bytes."""
    from mcap.reader import make_reader

    out = []
    for path in sorted((run_dir / "bag").glob("*.mcap")):
        with path.open("rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                out.append((channel.topic, message.log_time, hashlib.sha256(message.data).hexdigest()))
    return out


def _run_json(run_dir: Path) -> dict:
    info = json.loads((run_dir / "run.json").read_text())
    info.pop("workers")
    return _untimed(info)


def _untimed(value):
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in _TIMING}
    return value


def _frames(run_dir: Path) -> list[list[str]]:
    """frames.csv without its timing columns."""
    rows = [line.split(",") for line in (run_dir / "frames.csv").read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if not name.startswith("t_")]
    return [[r[i] for i in keep] for r in rows]


def assert_same_run(a: Path, b: Path) -> None:
    bag_a, bag_b = _bag_digest(a), _bag_digest(b)
    assert len(bag_a) > 20 and bag_a == bag_b
    for name in ("map_updated.pcd", "map_labels.pcd", "map_updated.free.npz"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert _frames(a) == _frames(b)
    assert _run_json(a) == _run_json(b)


@pytest.fixture(scope="module")
def single(small_scenario, tmp_path_factory):
    """The single-process run every parallel one must equal (high-dynamic flagging and map growth on,
    so the sequential parts beside inference are covered too)."""
    out = tmp_path_factory.mktemp("par") / "single"
    summary = detect(
        small_scenario / "session_b", small_scenario / "prior_map.pcd", out, _config(), workers=1
    )
    info = json.loads((out / "run.json").read_text())
    assert info["workers"] == {"workers": 1}
    assert summary.num_pc > 0 and summary.num_removed > 0  # the comparison has changes to compare
    return out


def _config() -> DetectConfig:
    return DetectConfig(dynamic=True, insert=True)


def test_two_workers_give_the_single_process_run(small_scenario, single, tmp_path, local_ray):
    out = tmp_path / "w2"
    detect(small_scenario / "session_b", small_scenario / "prior_map.pcd", out, _config(), workers=2)
    assert_same_run(single, out)
    workers = json.loads((out / "run.json").read_text())["workers"]
    assert workers["workers"] == 2 and workers["threads"] == 1
    assert workers["chunks"] == 5 and workers["deaths"] == 0  # 20 scans in chunks of 4


def test_two_workers_with_keyframes_give_the_single_process_run(small_scenario, tmp_path, local_ray):
    """Between keyframes the driver carries the keyframe's results: the same with workers as without."""
    config = DetectConfig(keyframe_distance=1.0)
    runs = {}
    for workers in (1, 2):
        runs[workers] = tmp_path / f"w{workers}"
        session, prior = small_scenario / "session_b", small_scenario / "prior_map.pcd"
        detect(session, prior, runs[workers], config, workers=workers)
    assert_same_run(runs[1], runs[2])
    keyframes = json.loads((runs[2] / "run.json").read_text())["keyframes"]
    assert 0 < keyframes["keyframes"] < 20  # some scans were carried


def test_a_killed_worker_is_replaced_and_the_output_is_identical(
    small_scenario, single, tmp_path, local_ray, monkeypatch
):
    monkeypatch.setenv(KILL_WORKER_AT, "2")  # ray.kill on the worker of the third chunk, once sent
    out = tmp_path / "killed"
    detect(small_scenario / "session_b", small_scenario / "prior_map.pcd", out, _config(), workers=2)
    assert_same_run(single, out)
    workers = json.loads((out / "run.json").read_text())["workers"]
    assert workers["deaths"] == 1 and workers["reruns"] >= 1


def test_an_input_error_in_a_worker_is_raised_as_it_is(
    small_scenario, tmp_path, local_ray, registered_detector
):
    from chamelion_cli.detect.detectors.base import DetectionOutput

    class FailsOnScan5:  # defined here: Ray ships it to the workers by value
        name = "fails-on-5"

        def __init__(self, **options: object) -> None:
            self.options = options

        def prepare(self, prior_map, config) -> None:
            pass

        def detect(self, frame):
            if frame.index == 5:
                raise InputError(f"scan {frame.index}: made to fail")
            n, k = frame.num_points, frame.num_map_points
            return DetectionOutput(np.zeros(n), np.ones(n), np.zeros(k), np.zeros(k))

    registered_detector(FailsOnScan5)
    out = tmp_path / "fails"
    config = DetectConfig(method="fails-on-5", fuse_scan=0.0, fuse_map=0.0)
    with pytest.raises(InputError, match="scan 5: made to fail"):
        detect(small_scenario / "session_b", small_scenario / "prior_map.pcd", out, config, workers=2)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name != "fails"]  # no temporary left either


def test_a_scan_that_kills_every_worker_stops_the_run(
    small_scenario, tmp_path, local_ray, registered_detector
):
    from chamelion_cli.detect.detectors.base import DetectionOutput
    from chamelion_cli.detect.parallel import MAX_ATTEMPTS

    deaths = tmp_path / "deaths"
    deaths.mkdir()

    class DiesOnScan5:  # the worker's process ends: what an out-of-memory kill looks like to Ray
        name = "dies-on-5"

        def __init__(self, **options: object) -> None:
            self.options = options

        def prepare(self, prior_map, config) -> None:
            pass

        def detect(self, frame):
            if frame.index == 5:
                (deaths / str(os.getpid())).touch()
                os._exit(1)
            n, k = frame.num_points, frame.num_map_points
            return DetectionOutput(np.zeros(n), np.ones(n), np.zeros(k), np.zeros(k))

    registered_detector(DiesOnScan5)
    out = tmp_path / "dies"
    config = DetectConfig(method="dies-on-5", fuse_scan=0.0, fuse_map=0.0)
    with pytest.raises(
        ClusterError, match=rf"scans 4\.\.7: the worker died on each of {MAX_ATTEMPTS} attempts"
    ):
        detect(small_scenario / "session_b", small_scenario / "prior_map.pcd", out, config, workers=2)
    assert not out.exists()
    assert len(list(deaths.iterdir())) == MAX_ATTEMPTS  # three workers died on it, no fewer


def _cli(*args: str, env: dict | None = None, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "chamelion_cli.cli", *args],
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def test_a_killed_driver_leaves_no_output_and_the_rerun_finishes(small_scenario, single, tmp_path):
    out = tmp_path / "run"
    marker = tmp_path / "paused"
    args = ["detect", str(small_scenario / "session_b"), "--map", str(small_scenario / "prior_map.pcd")]
    args += ["-o", str(out), "--workers", "2", "--dynamic", "--insert", "--quiet"]
    proc = _cli(*args, env={PAUSE_AT: "detect:scan:9", PAUSE_FILE: str(marker)}, start_new_session=True)
    deadline = time.monotonic() + 240
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)  # the driver only: its local Ray instance must go by itself
    proc.wait()
    assert not out.exists()  # nothing under the final name
    done = _cli(*args)
    _, stderr = done.communicate(timeout=300)
    assert done.returncode == 0, stderr
    assert_same_run(single, out)
    assert [p.name for p in tmp_path.iterdir() if p.name not in ("run", "paused")] == []


def test_sigterm_stops_a_run_with_workers_cleanly(small_scenario, tmp_path):
    """ray.init installs its own SIGTERM handler (exit 1, no clean-up); the command's own is back."""
    out = tmp_path / "run"
    marker = tmp_path / "paused"
    args = ["detect", str(small_scenario / "session_b"), "--map", str(small_scenario / "prior_map.pcd")]
    args += ["-o", str(out), "--workers", "2", "--quiet"]
    proc = _cli(*args, env={PAUSE_AT: "detect:scan:3", PAUSE_FILE: str(marker)})
    deadline = time.monotonic() + 240
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["paused"]  # no output, no temporary


def test_workers_without_ray_name_the_extra(small_scenario, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ClusterError, match=r"chamelion-cli\[cluster\]"):
        detect(small_scenario / "session_b", small_scenario / "prior_map.pcd", tmp_path / "r", workers=2)
    args = ["detect", str(small_scenario / "session_b"), "--map", str(small_scenario / "prior_map.pcd")]
    code = run([*args, "-o", str(tmp_path / "r"), "--workers", "2", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "pip install 'chamelion-cli[cluster]'" in err
    assert not (tmp_path / "r").exists()


def test_workers_below_one_are_refused(small_scenario, tmp_path, capsys):
    args = ["detect", str(small_scenario / "session_b"), "--map", str(small_scenario / "prior_map.pcd")]
    code = run([*args, "-o", str(tmp_path / "r"), "--workers", "0", "--quiet"])
    assert code == 2
    assert "--workers" in capsys.readouterr().err
    with pytest.raises(InputError, match="--workers"):
        detect(small_scenario / "session_b", small_scenario / "prior_map.pcd", tmp_path / "r", workers=0)
