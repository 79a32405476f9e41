"""Atomic outputs (``forcelang.io``): a file is replaced whole or not at all, and npz files round-trip."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from forcelang import io


def test_a_failed_write_leaves_the_previous_file_and_no_temporary(tmp_path):
    target = tmp_path / "out" / "table.csv"
    io.write_csv(target, pd.DataFrame({"a": [1, 2]}))
    before = target.read_bytes()
    with pytest.raises(RuntimeError, match="disk full"):
        with io.atomic_path(target) as tmp:
            tmp.write_text("half a fi")
            raise RuntimeError("disk full")
    assert target.read_bytes() == before
    assert sorted(p.name for p in target.parent.iterdir()) == ["table.csv"]


def test_outputs_get_the_usual_permissions_not_mkstemps_0600(tmp_path):
    io.write_text(tmp_path / "a.txt", "x")
    # what open() gives under the process's umask (read once, at import); mkstemp alone would give 0600
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~io._UMASK


def test_npz_and_json_round_trip(tmp_path):
    io.save_npz(tmp_path / "a.npz", x=np.arange(3, dtype=np.float32), name=np.array("mpnet"))
    back = io.load_npz(tmp_path / "a.npz")
    assert back["x"].tolist() == [0.0, 1.0, 2.0] and str(back["name"]) == "mpnet"
    io.write_json(tmp_path / "a.json", {"v": np.float64(0.5), "rows": np.arange(2)})
    assert io.read_json(tmp_path / "a.json") == {"v": 0.5, "rows": [0, 1]}
