"""The ``station`` command.

Each sub-command lives in a module of :mod:`station.commands` that defines
``register(subparsers)``; the module adds its parser and sets ``func`` to a
callable taking the parsed arguments and returning an exit code.

Exit codes: 0 success, 1 failure (device, daemon, registration), 2 bad
input or usage, 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from types import ModuleType

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2


def _chosen_command(argv: Sequence[str]) -> str | None:
    """The sub-command's module name in ``argv`` (``scan-once`` -> ``scan_once``), if any."""
    tokens = iter(argv)
    for token in tokens:
        if token == "--config":
            next(tokens, None)
        elif not token.startswith("-"):
            return token.replace("-", "_")
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser; with ``argv`` naming a known sub-command, only that command's module is imported.

    Command modules import the heavy libraries (Open3D, trimesh, SQLAlchemy)
    they need, so importing every one would cost each invocation seconds.
    """
    parser = argparse.ArgumentParser(
        prog="station",
        description="Scan Station: scan a modified prototype, find what changed, update its model.")
    parser.add_argument("--config", help="station config (default /etc/scan-station/station.toml)")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output on stderr (-vv for device traffic)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = _chosen_command(argv) if argv is not None else None
    module = _command_module(chosen) if chosen else None
    # Listing the package takes pkgutil and inspect: only without a known command (help, a typo).
    modules = [module] if module is not None else [
        importlib.import_module(f"station.commands.{name}") for name in _command_names()]
    for module in modules:
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def _command_names() -> list[str]:
    import pkgutil

    import station.commands as commands

    return sorted(info.name for info in pkgutil.iter_modules(commands.__path__))


def _command_module(name: str) -> ModuleType | None:
    """The module of sub-command ``name``, or None if there is none by that name."""
    if not name.isidentifier() or name.startswith("_"):
        return None
    qualified = f"station.commands.{name}"
    try:
        return importlib.import_module(qualified)
    except ModuleNotFoundError as exc:
        if exc.name != qualified:
            raise  # the command exists; something it imports is missing
        return None


def add_config_option(parser: argparse.ArgumentParser) -> None:
    """Accept ``--config`` after the sub-command too, without hiding the global one."""
    parser.add_argument("--config", default=argparse.SUPPRESS, help="station config file")


def configure_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(stream=sys.stderr, level=level,
                        format="%(levelname)s %(name)s: %(message)s")
    # Alembic logs INFO on every start (its plugins, "Running upgrade ..."): it
    # follows -v, whatever level a command gives the root logger.
    logging.getLogger("alembic").setLevel(level)
    wire_level = logging.DEBUG if verbose >= 2 else logging.INFO
    for name in logging.root.manager.loggerDict:
        if name.endswith(".wire"):
            logging.getLogger(name).setLevel(wire_level)


def main(argv: Sequence[str] | None = None) -> int:
    from core.errors import CoreError, InputError, RegistrationError
    from station.errors import ConfigError, StationError
    from station.lazy_imports import defer_open3d_plotly

    defer_open3d_plotly()
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("station: interrupted", file=sys.stderr)
        return 130
    except (InputError, ConfigError) as exc:
        print(f"station: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RegistrationError as exc:
        print(f"station: registration failed: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except (CoreError, StationError) as exc:
        print(f"station: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as exc:  # a device error tree lives in drivers; keep it one line too
        if type(exc).__module__.startswith(("drivers", "simulators")):
            print(f"station: error: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        return _unexpected(exc, args.verbose)


def _unexpected(exc: BaseException, verbose: int) -> int:
    """One line for an error no layer mapped (the traceback with ``-v``).

    A file system error naming a path is the user's path (exit 2); running
    out of memory says so; anything else is a bug of ours, said as such.
    """
    if isinstance(exc, OSError) and exc.filename is not None:
        print(f"station: error: {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        code = EXIT_BAD_INPUT
    elif isinstance(exc, MemoryError):
        print("station: error: out of memory (the input is too large for this machine)", file=sys.stderr)
        code = EXIT_FAILURE
    else:
        text = " ".join(str(exc).split())[:200]
        print(f"station: internal error: {type(exc).__name__}: {text} (run with -v for the traceback)",
              file=sys.stderr)
        code = EXIT_FAILURE
    if verbose:
        logger.error("traceback of the error above", exc_info=exc)
    return code


if __name__ == "__main__":
    sys.exit(main())
