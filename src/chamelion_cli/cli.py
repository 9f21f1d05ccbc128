"""The ``chamelion`` command line: a thin typer layer over the Python API.

Each command lives in ``chamelion_cli/commands/<name>.py`` and imports heavy packages only inside
its body, so ``chamelion --help`` is instant. Library code raises typed exceptions
(:mod:`chamelion_cli.errors`); :func:`run` turns them into one line on stderr and exit code 2, and
each :class:`~chamelion_cli.errors.ChamelionWarning` into one line ``chamelion: warning: ...``.

SIGTERM (``kill``, ``docker stop``, systemd) is handled like Ctrl-C: the command stops where it
is, its temporary outputs are removed on the way out, and it exits with 143 (130 for Ctrl-C).
"""

from __future__ import annotations

import os
import signal
import sys
import traceback
import warnings
from typing import TextIO

import typer

from chamelion_cli import __version__
from chamelion_cli.errors import ChamelionError, ChamelionWarning

HELP = """[bold]chamelion[/bold] keeps LiDAR maps true over months: it reads two sessions of the same place,
builds a clean static prior map from the first, and tells for every scan of the later one which
points are new (positive change), which map points are gone (negative change), and how far each
verdict can be trusted under occlusion; then it updates the map with a log-odds filter.

[bold]Examples[/bold]

  chamelion simulate demo --scene site --frames 40
  chamelion info demo/session_b
  chamelion build-map demo/session_a -o demo/prior.pcd
  chamelion detect demo/session_b --map demo/prior.pcd -o demo/run
  chamelion score demo/run --session demo/session_b --map demo/prior_map.pcd
"""

app = typer.Typer(
    name="chamelion",
    help=HELP,
    rich_markup_mode="rich",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

_state = {"debug": False}


class Terminated(BaseException):
    """Raised in the main thread when SIGTERM arrives (see :func:`main`).

    A BaseException like KeyboardInterrupt, so no ``except Exception`` swallows it and every
    clean-up that Ctrl-C runs runs for it too.
    """


def _on_sigterm(signum: int, frame: object) -> None:
    # A second SIGTERM must not cut the clean-up of the first short.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated()


def _version(value: bool) -> None:
    if value:
        typer.echo(f"chamelion {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
) -> None:
    _state["debug"] = debug


def _reflow(text: str) -> str:
    """Join the hard-wrapped lines of each prose paragraph so rich wraps them to the terminal.

    Paragraphs are separated by blank lines; a paragraph with an indented line (an example block,
    a table) keeps its line breaks.
    """
    out = []
    for para in text.split("\n\n"):
        lines = para.split("\n")
        if len(lines) > 1 and not any(line[:1].isspace() for line in lines):
            para = " ".join(line.strip() for line in lines)
        out.append(para)
    return "\n\n".join(out)


def _register_commands() -> None:
    from chamelion_cli.commands import ALL

    for module in ALL:
        module.register(app)
    for command in app.registered_commands:
        text = command.help or (command.callback.__doc__ if command.callback else None)
        if text:
            command.help = _reflow(text)


_register_commands()


def run(argv: list[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default: ``sys.argv[1:]``) and return the exit code."""
    with warnings.catch_warnings():
        python_shows = warnings.showwarning

        def show(
            message: Warning | str,
            category: type[Warning],
            filename: str,
            lineno: int,
            file: TextIO | None = None,
            line: str | None = None,
        ) -> None:
            # ours as one line on stderr; any other warning as Python shows it
            if issubclass(category, ChamelionWarning):
                print(f"chamelion: warning: {message}", file=sys.stderr)
            else:
                python_shows(message, category, filename, lineno, file, line)

        warnings.simplefilter("default", ChamelionWarning)
        warnings.showwarning = show
        return _run(argv)


def _run(argv: list[str] | None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args
    try:
        app(args=args, prog_name="chamelion", standalone_mode=True)
    except SystemExit as exc:
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except ChamelionError as exc:
        if debug:
            traceback.print_exc()
        print(f"chamelion: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("chamelion: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("chamelion: terminated", file=sys.stderr)
        return 143
    except Exception as exc:  # a bug, not bad input: still one line unless --debug
        if debug:
            traceback.print_exc()
        print(
            f"chamelion: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1
    return 0


def main() -> None:
    """Console-script entry point: SIGTERM stops the command like Ctrl-C (exit 143)."""
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        _omp_wait_policy()
        code = run()
    except Terminated:
        code = 143
    sys.exit(code)


def _omp_wait_policy() -> None:
    """Let OpenMP workers sleep instead of spin when other jobs already load the CPU.

    Spinning workers are much slower than sleeping ones when the other cores are busy, and faster
    on an idle machine (docs/benchmarks.md, "OpenMP wait policy"), so the policy follows the load
    at start-up; a value the user set wins. Must run before torch loads.
    """
    if "OMP_WAIT_POLICY" in os.environ or "GOMP_SPINCOUNT" in os.environ:
        return
    try:
        load = os.getloadavg()[0]
    except OSError:  # not available on this platform
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if load >= 0.75 * cores:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


if __name__ == "__main__":
    main()
