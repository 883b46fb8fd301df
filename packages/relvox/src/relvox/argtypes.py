"""argparse value types shared by the workspace's command lines (numbers within bounds, devices, clear
messages), and the output paths they write to."""

from __future__ import annotations

import argparse
import itertools
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path


def bounded(
    kind: type, *, minimum: float | None = None, maximum: float | None = None, exclusive_minimum: bool = False
) -> Callable[[str], float]:
    """An argparse ``type`` that parses ``kind`` (int or float) and checks ``minimum <= value <= maximum``
    (``minimum < value`` with ``exclusive_minimum``); floats must be finite."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {'an integer' if kind is int else 'a number'}, got {text!r}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be finite, got {text}")
        if minimum is not None and (value <= minimum if exclusive_minimum else value < minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if exclusive_minimum else '>='} {minimum}, got {text}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {text}")
        return value

    return parse


def device(text: str) -> str:
    """An argparse ``type`` for ``--device``: "cpu", "cuda" (under torchrun: each rank's own GPU) or
    "cuda:N"; whether that device is here is the command's to check (warp or torch)."""
    if text in ("cpu", "cuda") or (text.startswith("cuda:") and text[len("cuda:") :].isdigit()):
        return text
    raise argparse.ArgumentTypeError(f"must be cpu, cuda or cuda:N, got {text!r}")


def output_file(path: Path, *, flag: str) -> Path:
    """``path`` for a command to write, its missing parent folders made; ``ValueError`` if it is a folder."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag}: {path} is a folder; give a file")
    output_folder(path.parent, flag=flag)
    return path


def output_folder(path: Path, *, flag: str) -> Path:
    """The folder ``path`` for a command to write into, made with its parents if missing; ``ValueError`` if
    it is a file."""
    path = Path(path)
    missing = list(itertools.takewhile(lambda folder: not folder.exists(), (path, *path.parents)))
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ValueError(f"{flag}: cannot make the folder {path}: it or one above it is a file") from None
    except OSError as error:
        raise ValueError(f"{flag}: cannot make the folder {path} ({error.strerror})") from None
    if _made:
        _made[-1].extend(missing)
    return path


#: The folders :func:`output_folder` made, one list per open :func:`folders_removed_if_refused` block.
_made: list[list[Path]] = []


@contextmanager
def folders_removed_if_refused() -> Iterator[None]:
    """Folders that :func:`output_file` and :func:`output_folder` make inside the block are removed again,
    where still empty, if it raises: a refused command leaves no empty folders behind."""
    made: list[Path] = []
    _made.append(made)
    try:
        yield
    except BaseException:
        for folder in sorted(made, key=lambda folder: len(folder.absolute().parts), reverse=True):  # deepest first
            with suppress(OSError):  # not empty: the command wrote there, or another run did
                folder.rmdir()
        raise
    finally:
        _made.pop()
