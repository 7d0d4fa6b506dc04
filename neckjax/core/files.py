"""Atomic file writes: a file appears whole or not at all."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pandas as pd


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_csv_atomic(df: pd.DataFrame, path: str | Path, **kw) -> None:
    """Write a CSV so that ``path`` holds either the old content or the whole new table."""
    text = df.to_csv(None, index=False, float_format=kw.pop("float_format", "%.17g"), **kw)
    write_bytes_atomic(text.encode(), path)


def write_bytes_atomic(data: bytes, path: str | Path) -> None:
    """Write a file so that ``path`` holds either the old content or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(text: str, path: str | Path) -> None:
    write_bytes_atomic(text.encode(), path)



def read_json(path: str | Path, missing: str = "no such file"):
    """The JSON content of file ``path``; FileNotFoundError (``missing``) or ValueError naming the file."""
    import json

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {missing}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
