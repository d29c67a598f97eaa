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
import pkgutil
import sys
from collections.abc import Sequence

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="station",
        description="Scan Station: scan a modified prototype, find what changed, update its model.")
    parser.add_argument("--config", help="station config (default /etc/scan-station/station.toml)")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output on stderr (-vv for device traffic)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    import station.commands as commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"station.commands.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def add_config_option(parser: argparse.ArgumentParser) -> None:
    """Accept ``--config`` after the sub-command too, without hiding the global one."""
    parser.add_argument("--config", default=argparse.SUPPRESS, help="station config file")


def configure_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(stream=sys.stderr, level=level,
                        format="%(levelname)s %(name)s: %(message)s")
    wire_level = logging.DEBUG if verbose >= 2 else logging.INFO
    for name in logging.root.manager.loggerDict:
        if name.endswith(".wire"):
            logging.getLogger(name).setLevel(wire_level)


def main(argv: Sequence[str] | None = None) -> int:
    from core.errors import CoreError, InputError, RegistrationError
    from station.errors import ConfigError, StationError

    parser = build_parser()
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
        raise


if __name__ == "__main__":
    sys.exit(main())
