"""The pipeline's stages, one module each, which DVC runs as ``python -m stages.NAME`` (``dvc.yaml``).

Run that way, the package first checks ``params.yaml`` against its schema (:func:`forcelang.params_schema.check_stage`:
a bad param is one line naming its key, and the stage ends with exit status 1 before it starts anything), then starts
the stage's MLflow tracking agent before the stage's module imports torch or sentence-transformers
(:func:`forcelang.tracking.start_early`), so that the agent's own import of mlflow runs beside them rather than after.
"""

import sys
from pathlib import Path

if sys.argv[:1] == ["-m"] and "-m" in sys.orig_argv:  # Python is locating the module of `python -m stages.NAME`
    _module = sys.orig_argv[sys.orig_argv.index("-m") + 1]
    if _module.startswith(f"{__name__}."):
        from forcelang.params_schema import check_stage

        check_stage()

        from forcelang.tracking import start_early

        start_early(str(Path(__file__).with_name(_module.rpartition(".")[2] + ".py")))
