"""What a raw root is: its name, and its SHA-256 manifest (``SHA256SUMS`` beside the participant folders), checked
before ingest reads.

Where it sits: at the very start of ``raw -> ingest``. A raw root that ships with a manifest (the project's
``data/raw``) must still hold exactly the bytes it was published with: a file edited by hand, cut short by a copy or
removed would otherwise flow into every figure unnoticed. :func:`check_manifest` names each such file in one
:class:`~forcelang.rawdata.problems.Problem`. Files the manifest does not list (a participant added later) are not
its concern, and a raw root without a manifest is not checked at all.

:func:`dataset_name` is how the report and the tracking store name the data a run used: its path inside the
project, never a machine's absolute path, so that a report or an MLflow run can be shared as it is.

The format is the one ``sha256sum`` writes and checks (``<64 hex digits><two spaces><relative path>``), so
``sha256sum -c SHA256SUMS`` inside the folder gives the same verdict by hand.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path, PurePosixPath

from forcelang.rawdata.layout import open_regular, special_kind
from forcelang.rawdata.problems import Problem

MANIFEST = "SHA256SUMS"

_LINE = re.compile(r"^([0-9a-fA-F]{64}) [ *](.+)$")
_CHUNK = 1 << 20


def dataset_name(path: str | os.PathLike, root: str | os.PathLike | None = None) -> str:
    """``path`` as the project names it: relative to ``root`` (default: the working directory, a stage's project
    root) when it lies inside, else its folder name alone."""
    path, root = Path(path), Path(root or os.getcwd())
    if not path.is_absolute():
        return Path(os.path.normpath(path)).as_posix()
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return path.name


def file_sha256(path: Path) -> str:
    """The SHA-256 of a regular file (raises :class:`~forcelang.rawdata.layout.NotRegularFile` for a link, FIFO
    or device: nothing is followed, and nothing waits on a writer)."""
    digest = hashlib.sha256()
    with os.fdopen(open_regular(path), "rb") as fh:
        while block := fh.read(_CHUNK):
            digest.update(block)
    return digest.hexdigest()


def read_manifest(raw_dir: str | Path) -> tuple[dict[str, str], list[Problem]]:
    """``{relative path: sha256}`` of ``raw_dir``'s manifest (empty without one) and a problem per unreadable line.

    A path must stay inside ``raw_dir``: an absolute path or one with ``..`` is a problem, not a file to hash."""
    manifest = Path(raw_dir) / MANIFEST
    if not manifest.is_file():
        return {}, []
    entries: dict[str, str] = {}
    problems = []
    for number, line in enumerate(manifest.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        match = _LINE.match(line)
        relative = PurePosixPath(match.group(2)) if match else None
        if relative is None or relative.is_absolute() or ".." in relative.parts:
            problems.append(Problem(str(manifest), number, None, "expected '<sha256 hex>  <path inside the "
                                    f"folder>', found {line[:80]!r}"))
            continue
        entries[relative.as_posix()] = match.group(1).lower()
    return entries, problems


def check_manifest(raw_dir: str | Path) -> list[Problem]:
    """One problem per file of ``raw_dir``'s manifest that is missing or whose bytes no longer match; [] when every
    listed file matches or there is no manifest."""
    raw_dir = Path(raw_dir)
    entries, problems = read_manifest(raw_dir)
    for relative, expected in entries.items():
        path = raw_dir / relative
        if (kind := special_kind(path)) is not None:
            problems.append(Problem(str(path), None, None, f"listed in {MANIFEST} but {kind}: expected the regular "
                                                           "file it lists; it was not read"))
        elif not path.is_file():
            problems.append(Problem(str(path), None, None, f"listed in {MANIFEST} but missing"))
        elif (found := file_sha256(path)) != expected:
            problems.append(Problem(str(path), None, None, f"edited or damaged: its SHA-256 is {found[:12]}..., "
                                    f"{MANIFEST} says {expected[:12]}... (restore it with `git checkout -- "
                                    f"{path}`, or update its line in {MANIFEST} if the change is meant)"))
    return problems


def manifest_status(raw_dir: str | Path) -> str:
    """How the raw root stands against its manifest, for the report and the tracking store: ``"N files match
    SHA256SUMS"``, ``"no SHA256SUMS"`` or ``"K of N files differ from SHA256SUMS"``."""
    entries, _ = read_manifest(raw_dir)
    if not entries:
        return f"no {MANIFEST}"
    bad = len(check_manifest(raw_dir))
    return f"{bad} of {len(entries)} files differ from {MANIFEST}" if bad else f"{len(entries)} files match {MANIFEST}"
