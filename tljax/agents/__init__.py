"""tljax agents: shield pre-training (DQN, temporal-logic HER, curriculum), replay, ckpts."""

from tljax.agents.config import PretrainConfig, default_config, with_ablation
from tljax.agents.curriculum import held_out, sample_test_task, sample_training_task
from tljax.agents.dqn import path_status, reach_target, td_loss
from tljax.agents.her import Relabelled, relabel_episode
from tljax.agents.pretrain import (
    Metrics,
    Trainer,
    TrainState,
    Transition,
    make_env,
    make_train,
    shield_params,
)
from tljax.agents.replay import ReplayState, replay_add, replay_init, replay_sample

__all__ = [
    "Metrics",
    "PretrainConfig",
    "Relabelled",
    "ReplayState",
    "TrainState",
    "Trainer",
    "Transition",
    "default_config",
    "held_out",
    "make_env",
    "make_train",
    "path_status",
    "reach_target",
    "relabel_episode",
    "replay_add",
    "replay_init",
    "replay_sample",
    "sample_test_task",
    "sample_training_task",
    "shield_params",
    "td_loss",
    "with_ablation",
]
