"""The DP3 / Simple DP3 policy: the network (`dp3`, `model`, `sampler`), training (`data`, `train`, `runlog`),
checkpoints (`checkpoint`), deployment (`deploy`: one observation per control step in, actions out) and simulated
evaluation (`evaluate`)."""
