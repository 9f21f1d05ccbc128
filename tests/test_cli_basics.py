"""The CLI shell: help, version, panels, and the one-line error contract."""

from __future__ import annotations

import subprocess
import sys

from chamelion_cli import __version__
from chamelion_cli.cli import run


def test_version(capsys):
    assert run(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"chamelion {__version__}"


def test_help_lists_every_command(capsys):
    assert run(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ["info", "simulate", "build-map", "augment", "train", "detect", "score", "align"]:
        assert name in out
    assert "Examples" in out


def test_help_does_not_import_heavy_packages():
    code = (
        "import sys; from chamelion_cli.cli import run; run(['--help']); "
        "print([m for m in ('torch', 'open3d', 'matplotlib', 'scipy') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_help_prose_is_reflowed_but_example_blocks_keep_their_lines():
    from chamelion_cli.cli import _reflow

    text = "First line\ncontinues here.\n\n[bold]Examples[/bold]\n\n  chamelion a\n  chamelion b"
    assert (
        _reflow(text) == "First line continues here.\n\n[bold]Examples[/bold]\n\n  chamelion a\n  chamelion b"
    )


def test_omp_wait_policy_follows_load(monkeypatch):
    from chamelion_cli import cli

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.delenv("GOMP_SPINCOUNT", raising=False)
    monkeypatch.setattr(cli.os, "sched_getaffinity", lambda _pid: {0, 1}, raising=False)
    monkeypatch.setattr(cli.os, "getloadavg", lambda: (0.4, 0.4, 0.4))
    cli._omp_wait_policy()
    assert "OMP_WAIT_POLICY" not in cli.os.environ  # idle: spinning workers are faster
    monkeypatch.setattr(cli.os, "getloadavg", lambda: (1.9, 1.0, 1.0))
    cli._omp_wait_policy()
    assert cli.os.environ["OMP_WAIT_POLICY"] == "PASSIVE"  # busy: sleeping workers are faster
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    cli._omp_wait_policy()
    assert cli.os.environ["OMP_WAIT_POLICY"] == "ACTIVE"  # the user's choice wins
