# raw -> ingest -> normalize -> resample -> embed -> splits -> evaluate@(setting, model) -> report
#                                                    \-> train@model -> models/ -> roundtrip -> report, translate / describe
# Each stage lists exactly the code, data and params it reads, so DVC reruns only what a change touches (all but
# forcelang/tracking.py, which every stage imports and which changes no output: editing it reruns nothing).
# Every output DVC caches, but the report's metrics and figures, which are committed with dvc.lock: an output with
# `cache: false` or `persist: true` keeps DVC's run-cache off for its stage, and the run-cache is what lets a queued
# experiment restore every stage it does not change (docs/mlflow.md, "Experiments"). Every path
# comes from params.yaml's `paths` (the stages read the same keys), every model from its `models`: the `_b` and `_s`
# matrices are the binary and SBERT models, which differ in one input (the SBERT phrase table).
stages:
  ingest:
    cmd: python -m stages.ingest
    deps:
      - ${data.raw_dir}
      - stages/ingest.py
      - forcelang/io.py
      - forcelang/rawdata
      - forcelang/schemas.py
      - forcelang/vocab.py
    params:
      - data.raw_dir
      - data.on_invalid
      - data.max_force_newtons
      - preprocess.duration
    outs:
      - ${paths.trials}
      - ${paths.ingest_issues}

  normalize:
    cmd: python -m stages.normalize
    deps:
      - ${paths.trials}
      - stages/normalize.py
      - forcelang/io.py
      - forcelang/vocab.py
      - forcelang/preprocess.py
    params:
      - data.procedures
      - preprocess.normalize
    outs:
      - ${paths.normalized}
      - ${paths.norm_stats}

  resample:
    cmd: python -m stages.resample
    deps:
      - ${paths.normalized}
      - ${paths.norm_stats}
      - stages/resample.py
      - forcelang/io.py
      - forcelang/vocab.py
      - forcelang/preprocess.py
    params:
      - preprocess.duration
      - preprocess.steps
      - preprocess.trim
    outs:
      - ${paths.profiles}
      - ${paths.index}

  embed:
    cmd: python -m stages.embed
    deps:
      - ${paths.index}
      - stages/embed.py
      - forcelang/io.py
      - forcelang/phrases.py
      - forcelang/sbert.py
      - forcelang/vocab.py
    params:
      - embed.sbert_model
      - embed.direction_join
      - embed.batch_size
    outs:
      - ${paths.phrase_embeddings}

  embed_words:
    cmd: python -m stages.embed_words
    deps:
      - stages/embed_words.py
      - forcelang/io.py
      - forcelang/sbert.py
      - forcelang/phrases.py
      - forcelang/vocab.py
    params:
      - metrics.sbert_model
      - metrics.direction_join
    outs:
      - ${paths.word_embeddings}

  splits:
    matrix:
      setting: ${eval.settings}
    cmd: python -m stages.splits ${item.setting}
    deps:
      - ${paths.index}
      - stages/splits.py
      - forcelang/io.py
      - forcelang/splits.py
      - forcelang/vocab.py
    params:
      - eval.seed
      - eval.${item.setting}
    outs:
      - ${paths.splits}/${item.setting}.json

  # Binary-phrase models: they do not read the SBERT phrase table, so changing embed.sbert_model leaves them be.
  evaluate_b:
    matrix:
      setting: ${eval.settings}
      model: ${models.binary}
    cmd: python -m stages.evaluate ${item.setting} ${item.model}
    deps:
      - ${paths.profiles}
      - ${paths.index}
      - ${paths.splits}/${item.setting}.json
      - ${paths.word_embeddings}
      - stages/evaluate.py
      - forcelang/io.py
      - forcelang/progress.py
      - forcelang/sbert.py
      - forcelang/evaluate.py
      - forcelang/checkpoints.py
      - forcelang/protocol.py
      - forcelang/metrics.py
      - forcelang/pool.py
      - forcelang/models
      - forcelang/phrases.py
      - forcelang/preprocess.py
      - forcelang/vocab.py
    params:
      - ${item.model}
      - models.binary.${item.model}
      - binary
      - train.threads
      - train.precision
      - train.random_draws
      - train.device
      - train.batched
    outs:
      - ${paths.eval}/${item.setting}/${item.model}   # split checkpoints: paths.checkpoints, outside

  evaluate_s:
    matrix:
      setting: ${eval.settings}
      model: ${models.sbert}
    cmd: python -m stages.evaluate ${item.setting} ${item.model}
    deps:
      - ${paths.profiles}
      - ${paths.index}
      - ${paths.splits}/${item.setting}.json
      - ${paths.word_embeddings}
      - ${paths.phrase_embeddings}
      - stages/evaluate.py
      - forcelang/io.py
      - forcelang/progress.py
      - forcelang/sbert.py
      - forcelang/evaluate.py
      - forcelang/checkpoints.py
      - forcelang/protocol.py
      - forcelang/metrics.py
      - forcelang/pool.py
      - forcelang/models
      - forcelang/phrases.py
      - forcelang/preprocess.py
      - forcelang/vocab.py
    params:
      - ${item.model}
      - models.sbert.${item.model}
      - train.threads
      - train.precision
      - train.random_draws
      - train.device
      - train.batched
    outs:
      - ${paths.eval}/${item.setting}/${item.model}

  train_b:
    matrix:
      model: ${models.binary}
    cmd: python -m stages.train ${item.model}
    deps:
      - ${paths.profiles}
      - ${paths.index}
      - ${paths.norm_stats}
      - stages/train.py
      - forcelang/io.py
      - forcelang/progress.py
      - forcelang/sbert.py
      - forcelang/vocab.py
      - forcelang/models
      - forcelang/phrases.py
      - forcelang/preprocess.py
    params:
      - ${item.model}
      - models.binary.${item.model}
      - binary
      - train.threads
      - train.precision
      - train.random_draws
      - preprocess
      - translate
      - embed.sbert_model
      - train.device
    outs:
      - ${paths.models}/${item.model}

  train_s:
    matrix:
      model: ${models.sbert}
    cmd: python -m stages.train ${item.model}
    deps:
      - ${paths.profiles}
      - ${paths.index}
      - ${paths.norm_stats}
      - ${paths.phrase_embeddings}
      - stages/train.py
      - forcelang/io.py
      - forcelang/progress.py
      - forcelang/sbert.py
      - forcelang/vocab.py
      - forcelang/models
      - forcelang/phrases.py
      - forcelang/preprocess.py
    params:
      - ${item.model}
      - models.sbert.${item.model}
      - train.threads
      - train.precision
      - train.random_draws
      - preprocess
      - translate
      - embed.sbert_model
      - train.device
    outs:
      - ${paths.models}/${item.model}

  # Every MVV phrase through each trained model to force and back through each model to a phrase.
  roundtrip:
    cmd: python -m stages.roundtrip
    deps:
      - ${paths.models}
      - stages/roundtrip.py
      - forcelang/io.py
      - forcelang/sbert.py
      - forcelang/roundtrip.py
      - forcelang/mapping.py
      - forcelang/commands.py
      - forcelang/lexicon.py
      - forcelang/models
      - forcelang/phrases.py
      - forcelang/vocab.py
    params:
      - models
      - translate.method
      - translate.sigma
      - translate.direction_join
      - embed.sbert_model
    outs:
      - ${paths.roundtrip}

  report:
    cmd: python -m stages.report
    deps:
      - ${paths.eval}
      - ${paths.roundtrip}
      - ${paths.index}
      - ${paths.profiles}
      - ${paths.phrase_embeddings}
      - ${paths.word_embeddings}
      - ${paths.published}
      - stages/report.py
      - forcelang/io.py
      - forcelang/models/__init__.py
      - forcelang/models/base.py
      - forcelang/phrases.py
      - forcelang/sbert.py
      - forcelang/splits.py
      - forcelang/report.py
      - forcelang/paper.py
      - forcelang/rawdata
      - forcelang/schemas.py
      - forcelang/roundtrip.py
      - forcelang/faithful.py
      - forcelang/metrics.py
      - forcelang/preprocess.py
      - forcelang/vocab.py
    params:   # the whole file: the configuration section names every param that departs from the authors' code
      - params.yaml:
    outs:
      - ${paths.report}/results.parquet
      - ${paths.report}/examples.csv
      - ${paths.report}/README.md
    metrics:   # in git (cache: false), so that `dvc exp show` and `dvc metrics diff` read the committed baseline
      - ${paths.report}/metrics.json:
          cache: false
    plots:     # every figure (heatmaps per setting and per held-out word, example translations), in git likewise
      - ${paths.report}/figures:
          cache: false
