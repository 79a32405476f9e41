"""forcelang: cross-modality embeddings of robot force profiles and natural-language phrases.

Data flow (each arrow a DVC stage, each stage a thin entry point in ``stages/`` over this library):

    raw -> ingest -> normalize -> resample -> embed -> splits -> evaluate@(setting, model) -> report
                                                   \\-> train@model -> models/ -> translate / describe
"""

__version__ = "0.1.0"
