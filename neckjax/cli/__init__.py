"""The command line: python -m neckjax <command>."""

from .commands import COMMAND_MODULES, build_parser, main, run_scenarios  # noqa: F401
