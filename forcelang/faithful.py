"""The authors' released code as params: what ``params.yaml`` must say for the pipeline to behave like it (docs/method.md §9).

Where it sits: the report states, for the run it describes, which of these the params depart from (so a reader knows
whether a figure is the paper's configuration or a variant), and the tests check that ``params.yaml`` as shipped
departs from none. Each entry is a dotted params key and the value that reproduces the code of
``Shared-Language-Force-Embedding/shared-language-force-embedding`` (``src/`` and ``notebooks/results.ipynb``).
The encoders are not listed: the code's all-mpnet-base-v2 is the shipped default, but a run on the packaged MiniLM
is the same method with another encoder, which the report names separately.
"""

from __future__ import annotations

from typing import Any, Mapping

from forcelang.models import declared

#: The models of the authors' code (docs/method.md §5); a run that does not declare one of them is compared without it.
AUTHORS_MODELS = ("SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_S")

AUTHORS_CODE: dict[str, Any] = {
    "data.procedures": ["phrase_to_force"],          # Dataset.load(exclude_second_phase=True)
    "preprocess.normalize": "none",                  # no scaling of any kind
    "preprocess.trim": "strict",                     # force[time < 4]
    "preprocess.duration": 4.0,
    "preprocess.steps": 256,
    "embed.direction_join": "space",                 # merge_phrase: "Move slightly down forward."
    "metrics.direction_join": "space",               # score_direction: ' '.join(directions).strip()
    "translate.direction_join": "and",               # arbitrary_sentence_warpper: "Move slightly down and forward."
    "binary.vector": "data_words",                   # BinaryEmbedder(np.unique(merged), 2)
    "SVM_KNN.C": 32.0,
    "SVM_KNN.gamma": "scale",
    "SVM_KNN.knn": "nearest_trials",                 # NearestNeighbors over the label codes, 1 neighbour
    "SVM_KNN.k": 1,
    "SVM_KNN.ramp": "linspace",                      # np.linspace(0, J(T), 256)
    **{f"{m}.{k}": v for m in ("DMLP_B", "DMLP_S") for k, v in {
        "hidden": [512, 128], "activation_force_to_phrase": "silu", "dropout_force_to_phrase": 0.0,
        "dropout_phrase_to_force": 0.1, "epochs": 1024, "lr": 0.001, "noise": 0.05}.items()},
    **{f"{m}.{k}": v for m in ("DAE_B", "DAE_S") for k, v in {
        "hidden": [512, 128], "latent_dim": 16, "dropout": 0.1, "dropout_nets": "all", "epochs": 1024,
        "lr": 0.001, "noise": 0.05, "k_r": 1.0, "k_z": 1.0, "k_t": 1.0, "contrastive": "infonce",
        "temperature": 0.1}.items()},
    "DMLP_B.ce_scale": "vector_mean",                # phrase_cross_entropy: -mean(Y log(p + 1e-9))
    "DAE_B.ce_scale": "vector_mean",
    "train.precision": "fp32",
    "train.random_draws": "torch",                  # nn.Dropout
    "train.device": "auto",                          # globals.DEVICE = cpu: auto is the CPU where torch sees no CUDA
                                                     # device (the report names the device the fits ran on)
}


def lookup(params: Mapping[str, Any], key: str) -> Any:
    """The value of a dotted key in nested params; ``KeyError`` naming the key when it is absent."""
    value: Any = params
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            raise KeyError(f"params have no {key!r}")
        value = value[part]
    return value


def deviations(params: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{key: (value in params, the authors' value)}`` for every key of :data:`AUTHORS_CODE` that differs; the
    keys of a model the params do not declare (``models``) are not compared."""
    models = declared(params)
    out = {}
    for key, theirs in AUTHORS_CODE.items():
        section = key.split(".")[0]
        if section in AUTHORS_MODELS and section not in models:
            continue
        ours = lookup(params, key)
        if ours != theirs:  # 1 == 1.0: a YAML integer for a float param is no deviation
            out[key] = (ours, theirs)
    return out
