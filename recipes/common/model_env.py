"""Building the model env and loading Step I's artifacts, for Steps II and III."""

from __future__ import annotations

from torchrl.envs import EnvBase, TransformedEnv

from recipes.common.checkpoint import StepArtifacts
from recipes.common.factories import make_dynamics_model, make_sac_agent
from torchrl_safe.envs import LearnedModelEnv, get_task, make_constraint
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward

__all__ = ["make_model_env", "load_step1"]


def make_model_env(
    model,
    real_env: EnvBase,
    task: str,
    *,
    coef: float,
    eps: float,
    mode: str = "replace",
    weight: float = 1.0,
) -> TransformedEnv:
    """The learned-model env with the real task's constraint distance and potential field.

    ``mode="replace"`` is Step II's reward (the field alone); ``mode="add"`` Step III's
    (task reward plus ``weight`` times the field).
    """
    env = TransformedEnv(
        LearnedModelEnv(model, real_env, task=task), ConstraintDistance(make_constraint(task))
    )
    return env.append_transform(PotentialFieldReward(coef=coef, eps=eps, mode=mode, weight=weight))


def load_step1(cfg, env: EnvBase):
    """``(pi_free, dynamics_model, summary)`` from a finished Step I of ``cfg.run_dir``."""
    art = StepArtifacts(cfg.run_dir, "step1_free")
    if not art.is_done():
        raise FileNotFoundError(
            f"Step I is not finished in {art.dir}: run recipes/curriculum/step1_free.py "
            "(or curriculum.py) with the same run_dir first."
        )
    keys = ["observation", *get_task(cfg.env.task).context_keys]
    actor, _ = make_sac_agent(env, cfg.network.hidden_sizes, cfg.network.activation, keys)
    actor.load_state_dict(art.load("pi_free.pt"))
    model = make_dynamics_model(
        env, cfg.dynamics.hidden_sizes, cfg.dynamics.ensemble_size, cfg.network.activation
    )
    model.load_state_dict(art.load("dynamics.pt"))
    model.eval()
    return actor, model, art.summary()
