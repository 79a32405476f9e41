# A quick look at the whole protocol: every stage and every figure of `make repro`, on fewer splits and shorter fits.
# Run as a DVC experiment beside the faithful default:
#     make repro-quick               # = dvc exp run -n quick $(forcelang exp-args params/quick.yaml)
# Its report says at the top that it is a quick run: its numbers are not the paper's protocol (30 seeds, every
# held-out word, 1024 epochs), only a check that everything runs and roughly where it lands.
eval:
  workers: 1                     # each stage's few short fits in its own process: starting a worker pool costs more
  in_distribution:
    seeds: 3
  ood_modifier:
    words: [slightly, greatly]
  ood_direction:
    words: [left, up]
DMLP_B:
  epochs: 32
DMLP_S:
  epochs: 32
DAE_B:
  epochs: 32
DAE_S:
  epochs: 32
