"""The code MLflow runs to rebuild a logged forcelang translator (an MLflow *model from code*: the model is this
file plus its artifacts, never a pickled object); :mod:`forcelang.mlflow_model` logs it and describes the model."""

import mlflow.models

from forcelang.mlflow_model import TranslatorModel

mlflow.models.set_model(TranslatorModel())
