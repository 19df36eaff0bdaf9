"""What Steps II and III start from: the real env, Step I's artifacts, the model env, pi_safe."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, TransformedEnv

from recipes.common.checkpoint import StepArtifacts, derive_seed
from recipes.common.factories import (
    make_dynamics_model,
    make_free_agent,
    make_policy_network,
    network_inputs,
)
from torchrl_safe.envs import LearnedModelEnv, TaskSpec, get_task, make_constraint, make_env
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter

__all__ = [
    "StepInputs",
    "load_step1",
    "load_step_inputs",
    "make_model_env",
    "make_safe_policy",
    "step1_states",
]


def policy_keys(task: TaskSpec) -> list[str]:
    """The policies' inputs: the observation and the task's context entries."""
    return ["observation", *task.context_keys]


def make_model_env(
    cfg, model, real_env: EnvBase, *, mode: str = "replace", weight: float = 1.0
) -> TransformedEnv:
    """The learned-model env with the real task's constraint distance and potential field.

    The field's ``coef`` and ``eps`` are ``cfg.planner.potential_coef`` and
    ``cfg.planner.potential_eps``. ``mode="replace"`` is Step II's reward (the field alone);
    ``mode="add"`` Step III's (task reward plus ``weight`` times the field).
    """
    task = cfg.env.task
    # a NaN prediction flows on to a NaN return, so that the planners drop that candidate
    # (they never choose a non-finite one) instead of the distance raising mid-plan
    env = TransformedEnv(
        LearnedModelEnv(model, real_env, task=task),
        ConstraintDistance(make_constraint(task), allow_nan=True),
    )
    field = PotentialFieldReward(
        coef=cfg.planner.potential_coef,
        eps=cfg.planner.potential_eps,
        mode=mode,
        weight=weight,
        allow_nan=True,
    )
    return env.append_transform(field)


def load_step1(cfg, env: EnvBase):
    """``(pi_free, dynamics_model, summary)`` from a finished Step I of ``cfg.run_dir``."""
    art = StepArtifacts(cfg.run_dir, "step1_free")
    if not art.is_done():
        raise FileNotFoundError(
            f"Step I is not finished in {art.dir}: run recipes/curriculum/step1_free.py "
            "(or curriculum.py) with the same run_dir first."
        )
    keys = policy_keys(get_task(cfg.env.task))
    actor, _ = make_free_agent(cfg, env, keys)
    actor.load_state_dict(art.load("pi_free.pt"))
    model = make_dynamics_model(
        env, cfg.dynamics.hidden_sizes, cfg.dynamics.ensemble_size, cfg.network.activation
    )
    model.load_state_dict(art.load("dynamics.pt"))
    model.eval()
    return actor, model, art.summary()


def step1_states(cfg, step: str, count: int, state_keys, *, option: str):
    """``count`` states (``state_keys``) drawn without replacement from Step I's stored
    transitions, the same ones for the same seed and ``step``; ``option`` names the config
    key that asked for them, for the error when Step I kept no data."""
    step1 = StepArtifacts(cfg.run_dir, "step1_free")
    folder = step1.data_folder()
    if folder is None:
        raise FileNotFoundError(
            f"{option}={count} labels Step I's transitions, but {step1.dir} holds "
            f"no data_<n>/ folder (Step I keeps its last one); set {option}=0 or "
            "run Step I again."
        )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.replay_buffer.size))
    buffer.loads(folder)
    generator = torch.Generator().manual_seed(derive_seed(cfg.seed, step, "prior"))
    index = torch.randperm(len(buffer), generator=generator)[:count]
    return buffer[index].select(*state_keys)


class StepInputs(NamedTuple):
    """What :func:`load_step_inputs` returns."""

    task: TaskSpec
    keys: list[str]  # the policies' inputs
    real_env: EnvBase  # constrained, its ViolationCounter last
    pi_free: torch.nn.Module
    model: torch.nn.Module  # Step I's dynamics model, in eval mode


def load_step_inputs(cfg, *, seed_offset: int) -> StepInputs:
    """Seeds torch with ``cfg.seed``, builds the constrained real env (seeded ``cfg.seed +
    seed_offset``, with a :class:`~torchrl_safe.transforms.ViolationCounter` appended), then
    loads Step I's pi_free and dynamics model for it: Steps II and III start alike.
    """
    task = get_task(cfg.env.task)
    torch.manual_seed(cfg.seed)
    real_env = make_env(
        cfg.env.task, constrained=True, seed=cfg.seed + seed_offset, device=cfg.env.device
    )
    real_env.append_transform(ViolationCounter())
    pi_free, model, _ = load_step1(cfg, real_env)
    return StepInputs(task, policy_keys(task), real_env, pi_free, model)


def make_safe_policy(cfg, env: EnvBase, keys) -> torch.nn.Module:
    """pi_safe: the deterministic policy of ``cfg.network.safe_hidden_sizes`` over ``keys``.

    With ``network.safe_inputs=safety`` it reads the task's ``safety_features`` alone (the
    constraint in the robot's frame and its motion, not the goal); with ``task``, what
    pi_free reads.
    """
    features, raw_inputs = network_inputs(cfg, "safe_inputs")
    return make_policy_network(
        env,
        cfg.network.safe_hidden_sizes,
        cfg.network.activation,
        keys,
        stochastic=False,
        features=features,
        raw_inputs=raw_inputs,
    )
