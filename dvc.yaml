# raw -> ingest -> normalize -> resample -> embed -> splits -> evaluate@(setting, model) -> report
#                                                    \-> train@model -> models/ -> translate / describe
# Each stage lists exactly the code, data and params it reads, so DVC reruns only what a change touches.
stages:
  ingest:
    cmd: python -m stages.ingest
    deps:
      - ${data.raw_dir}
      - stages/ingest.py
      - forcelang/rawdata
      - forcelang/schemas.py
      - forcelang/vocab.py
    params:
      - data.raw_dir
      - data.on_invalid
    outs:
      - data/interim/trials.parquet
      - reports/ingest_issues.csv:
          cache: false

  normalize:
    cmd: python -m stages.normalize
    deps:
      - data/interim/trials.parquet
      - stages/normalize.py
      - forcelang/preprocess.py
    params:
      - data.procedures
      - preprocess.normalize
    outs:
      - data/interim/normalized.parquet
      - data/interim/norm_stats.csv:
          cache: false

  resample:
    cmd: python -m stages.resample
    deps:
      - data/interim/normalized.parquet
      - data/interim/norm_stats.csv
      - stages/resample.py
      - forcelang/preprocess.py
    params:
      - preprocess.duration
      - preprocess.steps
      - preprocess.trim
    outs:
      - data/processed/profiles.npz
      - data/processed/index.parquet

  embed:
    cmd: python -m stages.embed
    deps:
      - data/processed/index.parquet
      - stages/embed.py
      - forcelang/phrases.py
      - forcelang/sbert.py
      - forcelang/vocab.py
    params:
      - embed.sbert_model
      - embed.direction_join
      - embed.batch_size
    outs:
      - data/processed/phrase_embeddings.npz

  embed_words:
    cmd: python -m stages.embed_words
    deps:
      - stages/embed_words.py
      - forcelang/sbert.py
      - forcelang/phrases.py
      - forcelang/vocab.py
    params:
      - metrics.sbert_model
      - metrics.direction_join
    outs:
      - data/processed/word_embeddings.npz

  splits:
    matrix:
      setting: ${eval.settings}
    cmd: python -m stages.splits ${item.setting}
    deps:
      - data/processed/index.parquet
      - stages/splits.py
      - forcelang/splits.py
      - forcelang/vocab.py
    params:
      - eval.seed
      - eval.${item.setting}
    outs:
      - data/processed/splits/${item.setting}.json

  # Binary-phrase models: do not read the SBERT phrase embeddings, so changing embed.sbert_model leaves them be.
  evaluate_b:
    matrix:
      setting: ${eval.settings}
      model: [SVM_KNN, DMLP_B, DAE_B]
    cmd: python -m stages.evaluate ${item.setting} ${item.model}
    deps:
      - data/processed/profiles.npz
      - data/processed/index.parquet
      - data/processed/splits/${item.setting}.json
      - data/processed/word_embeddings.npz
      - stages/evaluate.py
      - forcelang/evaluate.py
      - forcelang/metrics.py
      - forcelang/models
      - forcelang/phrases.py
      - forcelang/vocab.py
    params:
      - ${item.model}
      - binary
      - train.threads
      - train.precision
    outs:
      - reports/eval/${item.setting}/${item.model}:
          persist: true   # per-split checkpoints inside survive an interrupted run (keyed by inputs + params)

  evaluate_s:
    matrix:
      setting: ${eval.settings}
      model: [DMLP_S, DAE_S]
    cmd: python -m stages.evaluate ${item.setting} ${item.model}
    deps:
      - data/processed/profiles.npz
      - data/processed/index.parquet
      - data/processed/splits/${item.setting}.json
      - data/processed/word_embeddings.npz
      - data/processed/phrase_embeddings.npz
      - stages/evaluate.py
      - forcelang/evaluate.py
      - forcelang/metrics.py
      - forcelang/models
      - forcelang/phrases.py
      - forcelang/vocab.py
    params:
      - ${item.model}
      - train.threads
      - train.precision
    outs:
      - reports/eval/${item.setting}/${item.model}:
          persist: true

  # Every MVV phrase through each trained model to force and back through each model to a phrase.
  roundtrip:
    cmd: python -m stages.roundtrip
    deps:
      - models
      - stages/roundtrip.py
      - forcelang/roundtrip.py
      - forcelang/models
      - forcelang/phrases.py
      - forcelang/vocab.py
    params:
      - eval.models
    outs:
      - reports/roundtrip.csv:
          cache: false

  report:
    cmd: python -m stages.report
    deps:
      - reports/eval
      - reports/roundtrip.csv
      - data/processed/index.parquet
      - data/processed/profiles.npz
      - data/processed/phrase_embeddings.npz
      - data/processed/word_embeddings.npz
      - stages/report.py
      - forcelang/report.py
      - forcelang/roundtrip.py
      - forcelang/faithful.py
      - forcelang/metrics.py
      - forcelang/preprocess.py
      - forcelang/vocab.py
    params:   # the evaluations already depend on the rest; these are what the configuration section prints
      - eval.settings
      - eval.models
      - translate.smooth
      - data
      - preprocess
      - embed.direction_join
      - metrics.direction_join
      - binary
      - SVM_KNN
      - DMLP_B
      - DMLP_S
      - DAE_B
      - DAE_S
      - train.precision
    outs:
      - reports/results.parquet:
          cache: false
      - reports/figures:
          cache: false
      - reports/examples.csv:
          cache: false
      - reports/README.md:
          cache: false
    metrics:
      - reports/metrics.json:
          cache: false

  train:
    matrix:
      model: [SVM_KNN, DMLP_B, DMLP_S, DAE_B, DAE_S]
    cmd: python -m stages.train ${item.model}
    deps:
      - data/processed/profiles.npz
      - data/processed/index.parquet
      - data/processed/phrase_embeddings.npz
      - stages/train.py
      - forcelang/models
      - forcelang/phrases.py
    params:
      - ${item.model}
      - binary
      - train.threads
      - train.precision
    outs:
      - models/${item.model}

# Every figure of the report stage (heatmaps per setting and per held-out word, example translations).
plots:
  - reports/figures
