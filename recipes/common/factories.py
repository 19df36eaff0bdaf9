"""``make_*`` factories shared by the recipes (SAC agent, replay buffer, logger, model)."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence

import torch
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.nn.distributions import NormalParamExtractor
from torch import nn
from torchrl.collectors import BaseCollector, Collector, MultiCollector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.modules.distributions import TanhNormal
from torchrl.objectives import SoftUpdate
from torchrl.objectives.sac import SACLoss
from torchrl.record.loggers import Logger, get_logger

from torchrl_safe.models import DynamicsModel, MultiInputMLP

__all__ = [
    "ACTIVATIONS",
    "LOGGER_BACKENDS",
    "make_logger",
    "make_replay_buffer",
    "make_free_agent",
    "make_sac_agent",
    "make_sac_loss",
    "sac_update",
    "make_sac_optimizer",
    "make_policy_network",
    "mlp_over",
    "tanh_normal_actor",
    "ScaledTanh",
    "make_dynamics_model",
    "make_collector",
    "reseed_collector",
    "set_num_threads",
    "task_features",
]

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU}
LOGGER_BACKENDS = ("csv", "wandb", "tensorboard", "", None)


def task_features(cfg):
    """The task's derived network inputs (``TaskSpec.policy_features``) if
    ``cfg.network.task_features`` is on, else ``None`` (the networks read the raw entries)."""
    from torchrl_safe.envs import get_task

    return get_task(cfg.env.task).policy_features if cfg.network.task_features else None


#: the ``network.<option>`` keys that can give one network the task's own features alone:
#: option -> (the value that does so, the ``TaskSpec`` attribute holding those features).
#: Their other value, ``task``, gives the network what pi_free reads.
FEATURE_INPUTS = {
    "free_inputs": ("egocentric", "free_features"),  # pi_free and its critics (make_free_agent)
    "safe_inputs": ("safety", "safety_features"),  # pi_safe (model_env.make_safe_policy)
    "choice_inputs": ("egocentric", "choice_features"),  # the choice (make_choice_module)
}


def network_inputs(cfg, option: str):
    """``(features, raw_inputs)`` for ``MultiInputMLP`` as ``cfg.network[option]`` (a key of
    :data:`FEATURE_INPUTS`) asks: the task's features alone, or pi_free's inputs."""
    value, attribute = FEATURE_INPUTS[option]
    if cfg.network[option] != value:
        return task_features(cfg), True
    from torchrl_safe.envs import get_task

    features = getattr(get_task(cfg.env.task), attribute)
    if features is None:  # the config check refuses this before any work
        raise ValueError(
            f"network.{option}={value}: task {cfg.env.task!r} has no {attribute}; use "
            f"network.{option}=task."
        )
    return features, False


def set_num_threads(cfg) -> None:
    """Sets torch's intra-op threads to the recipe's ``num_threads``.

    The recipes' networks are small: on a machine shared with other runs, torch's default
    (a thread per core, each spinning while it waits) loses more to contention than it gains.
    Measured on this 2-core machine with a second busy process: Racecar's Step I ran at 13
    frames/s with torch's default and at 93 frames/s with one thread.
    """
    torch.set_num_threads(int(cfg.num_threads))


def activation_class(name: str) -> type[nn.Module]:
    if name not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {name!r}.")
    return ACTIVATIONS[name]


def make_logger(
    backend: str | None,
    exp_name: str,
    log_dir: str | os.PathLike,
    *,
    project: str = "torchrl_safe",
    wandb_mode: str = "offline",
    config: dict | None = None,
) -> Logger | None:
    """A :mod:`torchrl.record.loggers` logger: CSV by default, wandb offline unless told.

    Args:
        backend (str): ``"csv"``, ``"wandb"``, ``"tensorboard"``, or ``""``/``None`` for no
            logger.
        exp_name (str): the experiment's name (a sub-folder of ``log_dir`` for CSV).
        log_dir (path): where the logs go.

    Keyword Args:
        project (str): the wandb project.
        wandb_mode (str): ``"offline"`` (default: no account, no network), ``"online"`` or
            ``"disabled"``. ``WANDB_MODE`` in the environment wins, as in wandb itself.
        config (dict): the run's configuration, recorded by wandb.
    """
    if backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger backend must be one of {LOGGER_BACKENDS}, got {backend!r}.")
    if not backend:
        return None
    if backend == "wandb":
        mode = os.environ.get("WANDB_MODE", wandb_mode)
        return get_logger(
            "wandb",
            logger_name=str(log_dir),
            experiment_name=exp_name,
            wandb_kwargs={
                "mode": mode,
                "project": project,
                "config": config or {},
                "dir": str(log_dir),
            },
        )
    return get_logger(backend, logger_name=str(log_dir), experiment_name=exp_name)


def log_metrics(logger: Logger | None, metrics: dict, step: int) -> None:
    """Logs every scalar of ``metrics`` at ``step`` (tensors are reduced to their mean)."""
    if logger is None:
        return
    for name, value in metrics.items():
        if isinstance(value, torch.Tensor):
            value = value.float().mean().item()
        logger.log_scalar(name, float(value), step=step)


def make_replay_buffer(size: int, batch_size: int, device=None) -> TensorDictReplayBuffer:
    """A uniform :class:`~torchrl.data.TensorDictReplayBuffer` on a lazy tensor storage."""
    if size < 1 or batch_size < 1:
        raise ValueError(f"size and batch_size must be >= 1, got {size} and {batch_size}.")
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size, device=device or "cpu"), batch_size=batch_size
    )


def mlp_over(
    env: EnvBase,
    in_keys: Sequence[str],
    out_features: int,
    hidden_sizes: Sequence[int],
    activation: str,
    head: nn.Module | None = None,
    *,
    features=None,
    raw_inputs: bool = True,
) -> MultiInputMLP:
    """A :class:`~torchrl_safe.models.MultiInputMLP` over ``in_keys`` of ``env`` (observation,
    context and action keys), with the task's derived inputs ``features`` if given (and
    only those with ``raw_inputs=False``)."""
    spec = env.full_observation_spec_unbatched.clone()
    spec.update(env.full_action_spec_unbatched)
    return MultiInputMLP.from_spec(
        spec,
        list(in_keys),
        out_features=out_features,
        num_cells=list(hidden_sizes),
        activation_class=activation_class(activation),
        head=head,
        features=features,
        raw_inputs=raw_inputs,
    )


def make_policy_network(
    env: EnvBase,
    hidden_sizes: Sequence[int],
    activation: str = "relu",
    in_keys: Sequence[str] = ("observation",),
    stochastic: bool = True,
    scale_lb: float = 0.1,
    *,
    features=None,
    raw_inputs: bool = True,
):
    """A tanh-Gaussian policy (``stochastic``) or a deterministic tanh policy for ``env``.

    The deterministic variant is what imitation trains (the safeguarding policy); the
    stochastic one is SAC's actor. ``raw_inputs=False``: the network reads ``features`` only.
    """
    action_spec = env.action_spec_unbatched
    act_dim = action_spec.shape[-1]
    in_keys = list(in_keys)
    if not stochastic:
        low, high = action_spec.space.low, action_spec.space.high
        head = ScaledTanh(low, high)
        net = mlp_over(
            env,
            in_keys,
            act_dim,
            hidden_sizes,
            activation,
            head,
            features=features,
            raw_inputs=raw_inputs,
        )
        return TensorDictModule(net, in_keys, ["action"])
    net = mlp_over(
        env,
        in_keys,
        2 * act_dim,
        hidden_sizes,
        activation,
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=scale_lb),
        features=features,
        raw_inputs=raw_inputs,
    )
    return tanh_normal_actor(net, in_keys, action_spec)


def tanh_normal_actor(
    net: nn.Module, in_keys: Sequence[str], action_spec, *, return_log_prob: bool = False
) -> ProbabilisticActor:
    """A :class:`~torchrl.modules.ProbabilisticActor` sampling a
    :class:`~torchrl.modules.distributions.TanhNormal` bounded by ``action_spec``'s box.

    ``net`` maps ``in_keys`` to the distribution's ``(loc, scale)``; the actor samples by
    default (``InteractionType.RANDOM``) and writes ``action_log_prob`` if
    ``return_log_prob``.
    """
    module = TensorDictModule(net, in_keys=list(in_keys), out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": action_spec.space.low,
            "high": action_spec.space.high,
            "tanh_loc": False,
        },
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=return_log_prob,
    )


class ScaledTanh(nn.Module):
    """Maps the real line onto the action box ``[low, high]``: ``c + h * tanh(x)``, with the
    box's centre ``c = (low + high) / 2`` and half-width ``h = (high - low) / 2``.

    ``low`` and ``high`` are the module's (saved) buffers; ``c`` and ``h`` are derived from
    them at construction and after every ``load_state_dict``, so that a call is two kernels
    (``tanh``, one ``addcmul``) instead of five: on one state, the head was about a fifth of
    a deployed mixture's call.
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())
        self.register_buffer("centre", (self.low + self.high) / 2, persistent=False)
        self.register_buffer("half_width", (self.high - self.low) / 2, persistent=False)
        self.register_load_state_dict_post_hook(ScaledTanh._derive)

    @staticmethod
    def _derive(module, incompatible_keys) -> None:
        # the loaded box replaces the one the derived buffers were made from
        with torch.no_grad():
            module.centre = (module.low + module.high) / 2
            module.half_width = (module.high - module.low) / 2

    def forward(self, x):
        return torch.addcmul(self.centre, self.half_width, torch.tanh(x))


def make_sac_agent(
    env: EnvBase,
    hidden_sizes: Sequence[int],
    activation: str = "relu",
    in_keys: Sequence[str] = ("observation",),
    *,
    features=None,
    raw_inputs: bool = True,
):
    """SAC's actor and Q network for ``env``, initialised on a fake tensordict.

    ``raw_inputs=False``: both read ``features`` alone, the critic the action besides.
    """
    actor = make_policy_network(
        env, hidden_sizes, activation, in_keys, features=features, raw_inputs=raw_inputs
    )
    critic_features = features
    if not raw_inputs:
        critic_features = functools.partial(_with_action, features)
    qvalue = ValueOperator(
        mlp_over(
            env,
            [*in_keys, "action"],
            1,
            hidden_sizes,
            activation,
            features=critic_features,
            raw_inputs=raw_inputs,
        ),
        in_keys=[*in_keys, "action"],
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.fake_tensordict()
        actor(td)
        qvalue(td)
    return actor, qvalue


def make_free_agent(cfg, env: EnvBase, in_keys: Sequence[str]):
    """pi_free and its Q network (:func:`make_sac_agent`) as ``cfg.network`` builds them:
    over the raw entries with the task's features, or (``network.free_inputs=egocentric``)
    over the task's free features alone. Step I trains them; Steps II-III rebuild pi_free."""
    features, raw_inputs = network_inputs(cfg, "free_inputs")
    return make_sac_agent(
        env,
        cfg.network.hidden_sizes,
        cfg.network.activation,
        in_keys,
        features=features,
        raw_inputs=raw_inputs,
    )


def _with_action(features, inputs) -> torch.Tensor:
    """A critic's derived inputs: the policy's, then the action."""
    return torch.cat([features(inputs), inputs["action"]], -1)


def make_sac_loss(
    actor,
    qvalue,
    gamma: float,
    polyak: float,
    alpha_init: float = 1.0,
    *,
    fixed_alpha: bool = False,
    target_entropy: float | str = "auto",
):
    """TorchRL's :class:`~torchrl.objectives.SACLoss` with two Q nets and its soft updater.

    ``fixed_alpha`` keeps the temperature at ``alpha_init`` (a high-entropy explorer) instead
    of tuning it towards ``target_entropy`` (TorchRL's ``"auto"``: minus the action's size;
    ``None`` counts as ``"auto"``).
    """
    loss = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=alpha_init,
        fixed_alpha=fixed_alpha,
        target_entropy="auto" if target_entropy is None else target_entropy,
    )
    loss.make_value_estimator(gamma=gamma)
    return loss, SoftUpdate(loss, eps=polyak)


def sac_update(loss: SACLoss, optimizer, target_updater: SoftUpdate, batch):
    """One SAC gradient step on ``batch`` (actor, critics and temperature with one optimiser),
    then the target networks' soft update; returns the loss tensordict."""
    out = loss(batch)
    total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    target_updater.step()
    return out


def make_sac_optimizer(loss: SACLoss, lr: float, weight_decay: float = 0.0):
    """One Adam over the actor, critic and temperature parameters."""
    params = [p for p in loss.parameters() if p.requires_grad]
    return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)


def make_dynamics_model(
    env: EnvBase, hidden_sizes: Sequence[int], ensemble_size: int = 1, activation: str = "relu"
) -> DynamicsModel:
    """A :class:`~torchrl_safe.models.DynamicsModel` sized for ``env``'s observation."""
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    return DynamicsModel(
        obs_dim,
        act_dim,
        hidden_sizes=tuple(hidden_sizes),
        ensemble_size=ensemble_size,
        activation=activation_class(activation),
    )


def make_collector(
    env: EnvBase,
    policy,
    *,
    frames_per_batch: int,
    total_frames: int,
    init_random_frames: int = 0,
    num_workers: int = 1,
    env_fn: Callable[[], EnvBase] | None = None,
    seed: int | None = None,
) -> BaseCollector:
    """An off-policy collector: TorchRL's :class:`~torchrl.collectors.Collector` on ``env``, or
    its :class:`~torchrl.collectors.MultiSyncCollector` over ``num_workers`` local processes.

    With one worker this is the collector Step I has always used (same arguments, same
    results). With more, each process builds its own env with ``env_fn`` and runs a copy of
    ``policy`` (updated by ``collector.update_policy_weights_()``); every batch holds
    ``frames_per_batch`` frames as ``[num_workers, frames_per_batch // num_workers]``, which
    ``batch.reshape(-1)`` flattens as a one-worker batch is. Random frames
    (``init_random_frames``) are counted over all workers, as with one.

    Args:
        env (EnvBase): the env a one-worker collector steps (seed it beforehand).
        policy: the policy to collect with (a TensorDict module).

    Keyword Args:
        frames_per_batch (int): frames per batch, over all workers.
        total_frames (int): frames to collect in all.
        init_random_frames (int): frames of uniformly random actions before ``policy`` acts.
        num_workers (int): ``1`` (default): ``env`` in this process; ``> 1``: that many
            processes, which must divide ``frames_per_batch``.
        env_fn (callable): builds a worker's env (picklable, e.g. a ``functools.partial``);
            required when ``num_workers > 1``.
        seed (int, optional): with ``num_workers > 1``, seeds the workers (their envs, torch
            and numpy, each from its own seed derived from this one, by TorchRL's
            ``MultiSyncCollector.set_seed``); ignored with one worker, whose ``env`` is
            seeded by the caller.

    Examples:
        >>> import functools
        >>> from torchrl.envs.utils import RandomPolicy
        >>> from torchrl_safe.envs import make_env
        >>> env = make_env("reacher", constrained=False, seed=0)
        >>> collector = make_collector(
        ...     env, RandomPolicy(env.action_spec), frames_per_batch=100, total_frames=100
        ... )
        >>> next(iter(collector)).shape
        torch.Size([100])
        >>> collector.shutdown()
        >>> make_collector(env, None, frames_per_batch=100, total_frames=100, num_workers=3)
        ... # doctest: +ELLIPSIS
        Traceback (most recent call last):
            ...
        ValueError: num_workers=3 must divide frames_per_batch=100 (each worker ...
    """
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be an int >= 1, got {num_workers!r}.")
    if num_workers == 1:
        return Collector(
            env,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            init_random_frames=init_random_frames,
            auto_register_policy_transforms=False,
        )
    if frames_per_batch % num_workers:
        raise ValueError(
            f"num_workers={num_workers} must divide frames_per_batch={frames_per_batch} "
            "(each worker collects an equal share of a batch)."
        )
    if env_fn is None:
        raise ValueError(f"env_fn is required with num_workers={num_workers} > 1.")
    collector = MultiSyncCollector(
        [env_fn] * num_workers,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        init_random_frames=init_random_frames,
        cat_results="stack",  # [workers, time], flattened by the caller like [time]
        auto_register_policy_transforms=False,
    )
    if seed is not None:
        collector.set_seed(seed)
    return collector


def reseed_collector(collector: BaseCollector, env: EnvBase, seed: int) -> None:
    """Starts new episodes in every env of ``collector`` from ``seed`` (where a checkpoint
    falls on episode boundaries), the same way :func:`make_collector` seeds a fresh one.

    One worker: ``env.set_seed(seed)`` then ``collector.reset()``. Several: TorchRL's
    ``set_seed`` on the workers (their envs, torch and numpy), which also resets them, so
    that a collector made after a restart with ``make_collector(..., seed=seed)`` collects
    what this one does.

    Examples:
        >>> from torchrl.envs.utils import RandomPolicy
        >>> from torchrl_safe.envs import make_env
        >>> env = make_env("reacher", constrained=False, seed=0)
        >>> collector = make_collector(
        ...     env, RandomPolicy(env.action_spec), frames_per_batch=50, total_frames=100
        ... )
        >>> reseed_collector(collector, env, 7)
        >>> collector.shutdown()
    """
    if isinstance(collector, MultiCollector):
        collector.set_seed(seed)
    else:
        env.set_seed(seed)
        collector.reset()
