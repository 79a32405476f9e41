# The project's own variants, all on together (docs/method.md §9: each is a param whose default is the authors' code).
# Run as a DVC experiment beside the faithful default:
#     make repro-improvements        # = dvc exp run -n improvements $(forcelang exp-args params/improvements.yaml)
# Only what a model does changes; the metrics (encoder, DirSim text) and the data stay the faithful ones, so the
# two tables compare like with like. Per-participant scaling (preprocess.normalize: max_abs) is left out: measured
# on the digitized data it makes every neural FPAcc ~3.5x worse (docs/method.md §3).
embed:
  direction_join: and            # "Move slightly down and forward." (docs/method.md §4) for the *_S models' phrase vectors
binary:
  vector: mvv62                  # docs/method.md §4's fixed 62-d vector, decoded over the words valid for each slot
SVM_KNN:
  knn: phrase_mean               # k-NN over distinct phrases (each its trials' mean J(T)), ties averaged
  ramp: cumulative               # J(T) * (i + 1) / 256: the rectangle-rule impulse of a constant force
DMLP_B:
  ce_scale: slot_sum             # the slots' cross-entropies summed, not divided by the vector length
DAE_B:
  dropout_nets: encoders         # the paper's text: dropout on the encoders only
  ce_scale: slot_sum
DAE_S:
  dropout_nets: encoders
