"""Progress bars that show on a terminal and stay quiet in CI logs (tqdm with ``disable=None``)."""

from __future__ import annotations

import os
from typing import Iterable, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def progress_enabled() -> bool:
    """True on an interactive terminal, unless ``CI`` or ``FORCELANG_QUIET`` is set."""
    if os.environ.get("CI") or os.environ.get("FORCELANG_QUIET"):
        return False
    return True


def bar(iterable: Iterable[T] | None = None, **kwargs) -> tqdm:
    """A tqdm bar; ``disable=None`` turns it off when stderr is not a TTY."""
    kwargs.setdefault("disable", None if progress_enabled() else True)
    kwargs.setdefault("dynamic_ncols", True)
    kwargs.setdefault("leave", False)
    return tqdm(iterable, **kwargs)
