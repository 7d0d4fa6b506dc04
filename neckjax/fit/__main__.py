"""``python -m neckjax.fit``: the same as ``python -m neckjax fit``."""

from __future__ import annotations

import sys


def main(argv=None) -> int:
    from ..cli.commands import main as cli_main

    argv = list(sys.argv[1:] if argv is None else argv)
    return cli_main(["fit", *argv])


if __name__ == "__main__":
    raise SystemExit(main())

