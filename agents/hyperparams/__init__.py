"""The zoo-format hyperparameter files shipped with kukapick."""

from pathlib import Path

DEFAULT_HYPERPARAMS = Path(__file__).resolve().parent / "dqn.yml"
