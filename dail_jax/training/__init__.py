"""Training (docs/TRAINING.md).

config      the run config (ml_collections), its checks and ``--config.a.b=V`` loading
loop        the trainer: ``run(config, workdir)``, checkpoints, learning curves, shipped copies
data        the training data of a config: host loader or device-resident arrays
losses      the gaze MDN's negative log-likelihood and the policy's action/gripper losses
"""
