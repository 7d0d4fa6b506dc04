"""``python -m neckjax.fit``: the same as ``python -m neckjax fit``."""

from __future__ import annotations

import sys


def main(argv=None) -> None:
    from neckjax.__main__ import run

    run(["fit", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
