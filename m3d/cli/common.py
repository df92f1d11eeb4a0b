"""Machinery every command shares: settings, common options, logging, devices, error reporting.

Nothing here imports torch at module level: `m3d --help` must stay instant.
"""

import logging
import signal
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NoReturn

import click

from m3d.errors import InputError, M3dError, ReaderGone, Terminated

CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"], "max_content_width": 100}
log = logging.getLogger("m3d")


@dataclass
class Settings:
    """Options that the group and every command accept; a command's own value wins."""

    verbosity: int = 0
    device: str = "auto"
    command: str = ""
    kept: str = ""  # what an interrupted command saved before it stopped


def _settings() -> Settings:
    return click.get_current_context().ensure_object(Settings)


def _set_verbosity(delta: int) -> Callable[[click.Context, click.Parameter, Any], None]:
    def callback(ctx: click.Context, param: click.Parameter, value: int) -> None:
        if value:
            settings = ctx.ensure_object(Settings)
            settings.verbosity += delta * value
            configure_logging(settings.verbosity)

    return callback


def verbosity_options(f: Callable) -> Callable:
    """-v/--verbose (repeatable: more detail, tracebacks) and -q/--quiet (warnings only)."""
    f = click.option(
        "-q",
        "--quiet",
        count=True,
        expose_value=False,
        callback=_set_verbosity(-1),
        help="Only print warnings and errors; no progress.",
    )(f)
    return click.option(
        "-v",
        "--verbose",
        count=True,
        expose_value=False,
        callback=_set_verbosity(1),
        help="Print more detail; with an error, its traceback.",
    )(f)


def _set_device(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    if value is not None:
        ctx.ensure_object(Settings).device = value


def device_option(f: Callable) -> Callable:
    """--device auto|cpu|cuda (auto: CUDA when present)."""
    return click.option(
        "--device",
        type=click.Choice(["auto", "cpu", "cuda"]),
        default=None,
        expose_value=False,
        callback=_set_device,
        is_eager=True,
        help="Where to compute: auto (CUDA when present), cpu or cuda.",
    )(f)


def allow_download_option(f: Callable) -> Callable:
    """--allow-download: let `--prior diffusers:ID` fetch a model missing from the cache."""

    def allow(ctx, param, value):
        if value:
            import os

            os.environ["M3D_ALLOW_DOWNLOAD"] = "1"

    return click.option(
        "--allow-download",
        is_flag=True,
        expose_value=False,
        callback=allow,
        is_eager=True,
        help="Let --prior diffusers:ID download a model missing from the Hugging Face cache.",
    )(f)


def resolve_device(name: str | None = None):  # -> torch.device
    """The torch device for `name` (default: the current --device); cuda must exist."""
    import torch

    name = name or _settings().device
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError(
            "--device cuda: no CUDA device is available to torch here; use --device cpu or auto"
        )
    return torch.device(name)


def verbosity() -> int:
    return _settings().verbosity


def configure_logging(level: int) -> None:
    """Log records go to stderr as 'm3d: message'; level from -v/-q."""
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("m3d: %(message)s"))
        log.addHandler(handler)
        log.propagate = False
    log.setLevel(logging.DEBUG if level > 0 else logging.WARNING if level < 0 else logging.INFO)


def run(group: click.Command, argv: list[str] | None = None, prog_name: str = "m3d") -> NoReturn:
    """Run the command line: one-line errors, exit codes 0/1/2, 130 on Ctrl-C, 143 on SIGTERM."""
    settings = Settings()
    configure_logging(0)
    signal.signal(signal.SIGTERM, _raise_terminated)
    code = 0
    try:
        result = group.main(args=argv, prog_name=prog_name, standalone_mode=False, obj=settings)
        code = result if isinstance(result, int) else 0
    except (click.exceptions.Abort, KeyboardInterrupt):  # click turns Ctrl-C into Abort
        code = _fail(f"interrupted; {settings.kept or 'nothing was written'}", 130, settings)
    except click.ClickException as error:
        where = error.ctx.command_path if getattr(error, "ctx", None) else "m3d"
        hint = f" (see '{where} --help')" if isinstance(error, click.UsageError) else ""
        code = _fail(
            f"{where}: error: {error.format_message()}{hint}", error.exit_code, prefix=False
        )
    except ReaderGone:
        _silence_stdout()
        code = ReaderGone.exit_code  # the reader went away, as `head` does; say nothing
    except M3dError as error:
        if settings.verbosity > 0:
            traceback.print_exc()
        code = _fail(f"error: {error}", error.exit_code, settings)
    except Terminated:
        code = _fail(f"terminated; {settings.kept or 'nothing was written'}", 143, settings)
    except BrokenPipeError:
        _silence_stdout()
        code = ReaderGone.exit_code
    except Exception as error:  # a bug: say so in one line, traceback with -v
        if settings.verbosity > 0:
            traceback.print_exc()
        message = f"internal error: {type(error).__name__}: {error}"
        code = _fail(f"{message} (run with -v for the traceback; please report it)", 1, settings)
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _silence_stdout()
    sys.exit(code)


def kept_on_interrupt(what: str) -> None:
    """Say, when the command stops on Ctrl-C or SIGTERM, what it saved first."""
    _settings().kept = what


def _fail(message: str, code: int, settings: Settings | None = None, prefix: bool = True) -> int:
    command = f"m3d {settings.command}" if settings and settings.command else "m3d"
    click.echo(f"{command}: {message}" if prefix else message, err=True)
    return code


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit says nothing more."""
    import os

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # an in-memory stdout: nothing to silence
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)
