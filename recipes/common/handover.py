"""Step III's handover labels: pi_safe taught the states the mixture hands it.

Step II trains pi_safe on the states it reaches itself, from rest or from Step I's states.
In Step III the mixture hands over from pi_free (or a detour) at speed, a few steps before an
obstacle, and sometimes a few steps later than its expert did. On Racecar pi_safe drove on
into the obstacle from those states where Step II's expert braked (``docs/design.md``,
"Handover labels"). With ``mixture.handover_states`` Step III starts by imagining such
handovers in the learned model and fine-tuning pi_safe on Step II's expert's labels there,
before the choice is trained, so that the choice MPC predicts with the pi_safe that acts.
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType

from recipes.common.checkpoint import StepArtifacts, derive_seed
from recipes.common.model_env import make_model_env, step1_states
from recipes.common.safeguard import label_with_expert, make_expert
from torchrl_safe.actors import SAFE
from torchrl_safe.envs import ImaginedRollout, make_constraint
from torchrl_safe.imitation import BCLoss, WeightedBCLoss, aggregate_and_fit

__all__ = ["handover_states", "near_obstacle_weights", "refine_pi_safe"]

#: the labels' weight entry with ``mixture.handover_near_weight`` (WeightedBCLoss's default)
WEIGHT_KEY = "bc_weight"


def near_obstacle_weights(distance: torch.Tensor, *, gain: float, scale: float) -> torch.Tensor:
    """``1 + gain * exp(-max(d, 0) / scale)`` per state: the handover fit's weights.

    ``d`` is the constraint distance of the labelled state (> 0 safe). Far from the
    obstacles a state counts once; at the boundary (or inside) ``1 + gain`` times, with
    ``scale`` the distance over which the extra weight falls by ``e``.
    """
    return 1.0 + gain * torch.exp(-distance.clamp(min=0.0) / scale)


def handover_states(
    model_env,
    drivers,
    pi_safe,
    starts: TensorDictBase,
    state_keys,
    *,
    delay: int,
    horizon: int,
    generator: torch.Generator,
) -> TensorDictBase:
    """Imagined handovers: the states pi_safe reaches after taking over from a driver.

    Each start state goes to one of ``drivers`` (in turn), which drives it ``d`` steps
    through ``model_env`` (``d`` uniform in ``0..delay``, per start); pi_safe then acts
    ``horizon`` steps from where the driver left it. The result is the handover states and
    every valid state pi_safe reached after them (``state_keys``, flat): where a late
    handover leaves pi_safe, whatever the choice was. Deterministic policies; the draws
    come from ``generator``.
    """
    base = getattr(model_env, "base_env", model_env)
    handed = []
    groups = torch.arange(starts.numel()) % len(drivers)
    for index, driver in enumerate(drivers):
        part = starts[groups == index].select(*state_keys)
        if not part.numel():
            continue
        delays = torch.randint(0, delay + 1, (part.numel(),), generator=generator)
        if delay:
            rollout = ImaginedRollout(
                base,
                driver,
                horizon=delay,
                exploration_type=ExplorationType.DETERMINISTIC,
                generator=generator,
            )
            out = rollout(part.clone())
            valid = out.get(rollout.mask_key).reshape(*out.batch_size)
            # the state after d driven steps: the start itself (d = 0) or next of step d - 1
            rows = torch.arange(part.numel())
            moved = delays > 0
            last = (delays - 1).clamp(min=0)
            reached = out.get("next").select(*state_keys)[rows, last]
            keep = ~moved | valid[rows, last]
            reached[~moved] = part[~moved]
            part = reached[keep]
        handed.append(part)
    handed = torch.cat(handed)
    rollout = ImaginedRollout(
        base,
        pi_safe,
        horizon=horizon,
        exploration_type=ExplorationType.DETERMINISTIC,
        generator=generator,
    )
    after = rollout.transitions(rollout(handed.clone())).get("next").select(*state_keys)
    return torch.cat([handed, after])


def refine_pi_safe(
    cfg: DictConfig, art: StepArtifacts, model, real_env, pi_free, pi_safe, policies, state_keys
) -> dict:
    """Fine-tunes ``pi_safe`` on imagined handovers (``mixture.handover_states``), once.

    ``mixture.handover_rounds`` rounds of DAgger in the learned model, no real step: in
    each, new Step I states are the starts, the drivers are the mixture's sub-policies other
    than pi_safe (pi_free and its detours), the delay is up to ``mixture.horizon`` steps (how
    far ahead the choice MPC looks), and pi_safe as it is now acts
    ``mixture.handover_horizon`` steps from the handover (:func:`handover_states`); about
    ``mixture.handover_states`` states per round, each labelled with one plan of Step II's
    expert (random shooting on the field alone), join one buffer, and pi_safe, from Step
    II's weights, is refitted on all of it for ``mixture.handover_epochs`` epochs (null:
    ``mixture.epochs``). Round ``r + 1`` so sees where round ``r``'s pi_safe went wrong.
    With ``mixture.handover_near_weight`` > 0 the fit weighs each label by the state's
    distance to the constraint (:func:`near_obstacle_weights`, over
    ``mixture.handover_near_scale``; :class:`~torchrl_safe.imitation.WeightedBCLoss`): the
    few labels next to an obstacle, where pi_safe must brake or steer, against the many far
    from one, where it only brakes. The result is ``<step>/pi_safe.pt``; a
    resumed step loads it instead of labelling again. Returns the report, also in
    ``<step>/handover.json`` (``handover_labels``: the buffer's states, ``handover_loss``:
    the last fit's loss), or ``{}`` when the option is 0 (the thesis' pi_safe, as Step II
    left it).
    """
    count = cfg.mixture.handover_states
    if not count:
        return {}
    if art.path("pi_safe.pt").exists():
        pi_safe.load_state_dict(art.load("pi_safe.pt"))
        return art.read_json("handover.json")
    horizon, rounds = cfg.mixture.handover_horizon, cfg.mixture.handover_rounds
    generator = torch.Generator().manual_seed(derive_seed(cfg.seed, art.step, "handover"))
    # about count states per round: each start gives its handover state and horizon more
    per_round = max(1, count // (horizon + 1))
    starts = step1_states(
        cfg,
        f"{art.step}/handover",
        rounds * per_round,
        state_keys,
        option="mixture.handover_states",
    )
    field_env = make_model_env(cfg, model, real_env, mode="replace")
    proposal = pi_free if cfg.planner.proposal == "free" else None
    expert = make_expert(cfg, field_env, proposal)
    drivers = [p for i, p in enumerate(policies) if i != SAFE]
    gain = cfg.mixture.get("handover_near_weight") or 0.0
    epochs = cfg.mixture.get("handover_epochs") or cfg.mixture.epochs
    constraint = make_constraint(cfg.env.task) if gain else None
    loss = WeightedBCLoss(pi_safe, weight_key=WEIGHT_KEY) if gain else BCLoss(pi_safe)
    # a round labels at most per_round * (horizon + 1) states
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(rounds * per_round * (horizon + 1)))
    optimizer = torch.optim.Adam([p for p in loss.parameters() if p.requires_grad], lr=1e-3)
    for index in range(rounds):
        with torch.no_grad():
            states = handover_states(
                field_env,
                drivers,
                pi_safe,
                starts[index * per_round : (index + 1) * per_round],
                state_keys,
                delay=cfg.mixture.horizon,
                horizon=horizon,
                generator=generator,
            )
            labelled = label_with_expert(expert, states, state_keys)
            if gain:
                weights = near_obstacle_weights(
                    constraint.distance(labelled),
                    gain=gain,
                    scale=cfg.mixture.handover_near_scale,
                )
                labelled.set(WEIGHT_KEY, weights)
        report = aggregate_and_fit(buffer, labelled, loss, optimizer, epochs=epochs)
        print(
            f"[{art.step}] handover round {index}: {labelled.numel()} imagined states, "
            f"loss {report['loss']:.3g}"
        )
    report = {"handover_labels": len(buffer), "handover_loss": report["loss"]}
    art.write_json("handover.json", report)  # before pi_safe.pt, which marks the work done
    art.save("pi_safe.pt", pi_safe.state_dict())
    return report
