"""argparse value types shared by the subcommands, so every flag words its errors the same way."""

from __future__ import annotations

import argparse


def positive_int(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}") from None
    if n <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}")
    return n


def positive_float(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not 0 < x < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value!r}")
    return x


def size(value: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` such as ``512x512``, 16..8192 per side."""
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 512x512, got {value!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size {value} out of range (16..8192 per side)")
    return w, h


def check_writable(path, flag: str) -> None:
    """Before a long run: ``path`` can be written (its folder exists or can be made, it is no folder, and
    it or its folder is writable), else one clear error naming ``flag``; nothing is created."""
    import os
    from pathlib import Path

    from facerig.errors import FacerigError

    p = Path(path)
    if p.is_dir():
        raise FacerigError(f"{flag} {p}: is a folder, not a file")
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    target = p if p.exists() else parent
    if not parent.is_dir() or not os.access(target, os.W_OK):
        raise FacerigError(f"{flag} {p}: cannot be written ({target} is not writable)")
