# AXIS_X (forcelang/models/axis.py) beside the paper's five, on the full protocol with leave-one-participant-out:
#     make repro-beyond        # = dvc exp run -n beyond $(forcelang exp-args params/beyond.yaml)
# docs/results-digitized/beyond-the-paper.md compares it with the best of the five in every cell.
models:
  sbert: {DMLP_S: dmlp, DAE_S: dae, AXIS_X: axis}
eval:
  settings: [in_distribution, ood_modifier, ood_direction, loso]
