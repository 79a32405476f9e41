"""What the bench scripts share on the command line: ``typer.run`` with argparse-style many-valued options.

Click (under typer) gives an option one value per flag; the bench scripts' ``--models`` always took several
(``--models DAE_B DMLP_S``, argparse's ``nargs="+"``), so :func:`run` rewrites such an option's values into one
flag each before typer parses them. Imported as ``bench._cli`` (``python -m bench.X``) or ``_cli`` (``python
bench/X.py``, where the script's folder is on ``sys.path``).
"""

from __future__ import annotations

import sys
from typing import Callable, Sequence

import typer


def spread(argv: Sequence[str], variadic: Sequence[str]) -> list[str]:
    """``argv`` with every value that follows an option of ``variadic`` given its own flag: ``--models A B --epochs
    8`` -> ``--models A --models B --epochs 8``; values run up to the next argument that starts with ``-``."""
    out: list[str] = []
    flag = None
    for arg in argv:
        if arg.startswith("-"):
            flag = arg if arg in variadic else None
        elif flag is not None and out[-1] != flag:
            out.append(flag)
        out.append(arg)
    return out


def run(main: Callable[..., None], *, variadic: Sequence[str] = ()) -> None:
    """``typer.run(main)``, each option of ``variadic`` taking all the values that follow it."""
    sys.argv[1:] = spread(sys.argv[1:], variadic)
    typer.run(main)
