"""A model's files are a function of its fit: saving one fitted model twice, or fitting it twice with the same seed,
writes byte-identical files, for every model params.yaml declares. The MLflow registry tells versions apart by these
bytes (``forcelang.mlflow_model.folder_digest``) and DVC the stages downstream of the model, so the same fit must stay
the same version and leave the round trip unchanged. Also: the rewritten ``model.skops`` loads as skops wrote it,
shared references and the allow-list check included."""

from __future__ import annotations

import collections
import hashlib
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import skops.io

from conftest import repo_params, synthetic_study
from forcelang import vocab
from forcelang.models import declared, load_model, make_model, save_model
from forcelang.models.svm_knn import SVMKNN, reproducible_skops
from forcelang.models.training import set_threads
from forcelang.phrases import BinaryVector, PhraseTable

DECLARED = list(declared(repo_params()))


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> None:
    set_threads(1)


def fit(name: str, study):
    """Model ``name`` from the shipped params (2 epochs for the neural ones), fitted on ``study``."""
    params = repo_params(epochs=2)
    if declared(params)[name].encoding == "binary":
        vectors = BinaryVector.from_params(params, study[1])
    else:
        vectors = PhraseTable(phrases=vocab.MVV_PHRASES, model="random-32",
                              vectors=np.random.default_rng(1).normal(size=(len(vocab.MVV_PHRASES), 32)))
    return make_model(params, name, phrase_vectors=vectors).fit(*study)


def file_bytes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("name", DECLARED)
def test_the_same_fit_writes_the_same_bytes(name, tmp_path, monkeypatch) -> None:
    study = synthetic_study(repeats=1)
    first = fit(name, study)
    once = file_bytes(save_model(first, tmp_path / "once" / name))
    clock = time.time
    monkeypatch.setattr(time, "time", lambda: clock() + 400 * 86400 + 7)  # another day and second: zip dates differ
    again = file_bytes(save_model(first, tmp_path / "again" / name))
    monkeypatch.undo()
    refit = save_model(fit(name, study), tmp_path / "refit" / name)  # new objects, new ids, the same seed
    assert once == again == file_bytes(refit)
    assert len(once) >= 2  # config.json and the weights at least
    loaded = load_model(refit)
    phrases = study[1][:4]
    assert np.array_equal(loaded.phrase_to_force(phrases), first.phrase_to_force(phrases))
    assert loaded.force_to_phrase(study[0]) == first.force_to_phrase(study[0])


def test_model_skops_names_no_object_id_or_save_time(tmp_path) -> None:
    study = synthetic_study(repeats=1)
    folder = save_model(fit("SVM_KNN", study), tmp_path / "SVM_KNN")
    with zipfile.ZipFile(folder / "model.skops") as archive:
        infos = archive.infolist()
    assert infos[0].filename == "schema.json"
    arrays = [info.filename for info in infos[1:]]
    assert arrays and all(name.removesuffix(".npy").isdigit() and int(name[:-4]) < 10_000 for name in arrays)
    assert {info.date_time for info in infos} == {(1980, 1, 1, 0, 0, 0)}
    assert {info.compress_type for info in infos} == {zipfile.ZIP_STORED}


def test_the_rewritten_archive_loads_as_skops_wrote_it() -> None:
    """The same types declared (what the allow-list check reads), equal content, and an array shared by two keys
    still one object after loading, as skops' own file gives."""
    shared = np.arange(6.0).reshape(2, 3)
    state = {"a": shared, "b": shared, "c": [1, 2.5, "x", None, (3, 4)], "d": np.float64(0.25), "e": np.int64(7)}
    raw = skops.io.dumps(state)
    rewritten = reproducible_skops(raw)
    assert rewritten != raw and reproducible_skops(rewritten) == rewritten
    assert skops.io.get_untrusted_types(data=rewritten) == skops.io.get_untrusted_types(data=raw)
    trusted = skops.io.get_untrusted_types(data=raw)
    expected, loaded = skops.io.loads(raw, trusted=trusted), skops.io.loads(rewritten, trusted=trusted)
    assert loaded.keys() == expected.keys()
    assert np.array_equal(loaded["a"], shared) and loaded["a"] is loaded["b"]
    assert (expected["a"] is expected["b"]) == (loaded["a"] is loaded["b"])
    assert loaded["c"] == expected["c"] and loaded["d"] == expected["d"] and loaded["e"] == expected["e"]


def test_a_rewritten_archive_of_other_types_is_still_refused(tmp_path) -> None:
    study = synthetic_study(repeats=1)
    folder = save_model(fit("SVM_KNN", study), tmp_path / "SVM_KNN")
    (folder / "model.skops").write_bytes(reproducible_skops(skops.io.dumps({"modifier": collections.Counter(a=1)})))
    with pytest.raises(ValueError, match=r"model\.skops: refusing to load types .*collections\.Counter"):
        SVMKNN.load(folder)
