"""tljax networks: observation CNN, skeleton-path encoders (jraph GNN, LSTM), shield Q-net, Q_R."""

from tljax.networks.encoders import (
    ObservationCNN,
    PatchConv,
    PathGCN,
    PathGNN,
    PathLSTM,
    suffix_graphs,
)
from tljax.networks.reward import RewardQNetwork
from tljax.networks.shield import ShieldEnsemble, ShieldQNetwork, stack_params, task_value

__all__ = [
    "ObservationCNN",
    "PatchConv",
    "PathGNN",
    "PathGCN",
    "PathLSTM",
    "RewardQNetwork",
    "ShieldEnsemble",
    "ShieldQNetwork",
    "stack_params",
    "suffix_graphs",
    "task_value",
]
