"""`chamelion batch` on the command line: the plan, the one-line errors and the exit codes."""

from __future__ import annotations

import json
import sys

from chamelion_cli.cli import run


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("chamelion: error: "), err
    return err[0]


def test_a_bad_manifest_is_one_line_and_exit_2(tmp_path, capsys):
    manifest = tmp_path / "fleet.toml"
    manifest.write_text('output = "out"\n[[site]]\nname = "north"\nsessions = []\n')
    assert run(["batch", str(manifest)]) == 2
    line = _one_error_line(capsys)
    assert str(manifest) in line and "site 'north'" in line and "sessions" in line and "empty" in line
    assert run(["batch", str(tmp_path / "none.toml")]) == 2
    assert "batch manifest not found" in _one_error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_workers_without_ray_is_one_line_naming_the_extra(scenario, kit, tmp_path, capsys, monkeypatch):
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", {"north": ("session_a",)}))
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as where it is not installed
    assert run(["batch", str(manifest), "--workers", "2", "--no-progress"]) == 2
    line = _one_error_line(capsys)
    assert "needs Ray" in line and "pip install 'chamelion-cli[cluster]'" in line, line
    assert run(["batch", str(manifest), "--ray-address", "auto", "--no-progress"]) == 2
    assert "--ray-address needs Ray" in _one_error_line(capsys)
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_options_checked_before_anything_runs(scenario, kit, tmp_path, capsys):
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", {"north": ("session_a",)}))
    assert run(["batch", str(manifest), "--site", "south"]) == 2
    assert "no site named 'south' (its sites: north)" in _one_error_line(capsys)
    assert run(["batch", str(manifest), "--workers", "0"]) == 2
    assert "workers must be a whole number of at least 1" in _one_error_line(capsys)
    assert run(["batch", str(manifest), "--workers", "2", "--session-workers", "2"]) == 2
    assert "session_workers > 1 runs the sites one at a time" in _one_error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_dry_run_prints_the_plan_and_writes_nothing(scenario, kit, tmp_path, capsys):
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(
        kit.manifest_text(scenario, "out", {"north": ("session_a",), "south": ("session_b",)})
    )
    assert run(["batch", str(manifest), "--dry-run", "--site", "south"]) == 0
    out = capsys.readouterr().out
    assert "south" in out and "make the site" in out and "north" not in out
    assert not (tmp_path / "out").exists()


def test_a_failed_site_is_one_error_line_each_exit_2_and_the_others_done(scenario, kit, tmp_path, capsys):
    bad = tmp_path / "week1.mcap"
    kit.corrupt_copy(scenario, bad)
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", {"good": ("session_a",), "bad": (str(bad),)}))
    assert run(["batch", str(manifest), "--no-progress"]) == 2
    err = capsys.readouterr().err.splitlines()
    errors = [line for line in err if line.startswith("chamelion: error: ")]
    assert len(errors) == 1 and errors[0].startswith("chamelion: error: site bad: session 1 (week1.mcap): ")
    record = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert [(s["name"], s["status"]) for s in record["sites"]] == [("good", "done"), ("bad", "failed")]
    assert run(["batch", str(manifest), "--no-progress", "--site", "good"]) == 0  # done: nothing to do
