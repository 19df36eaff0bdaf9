"""Latency per action at deployment: the distilled pi_safe and the mixture against the MPC.

The thesis' argument for distilling the model-based expert into networks is the cost of a
decision: the Step II expert plans (random shooting through the learned model) at every
step, pi_safe and the mixture are a few small matrix products. This script times one action
for one real state (batch ``[]``, no gradients, deterministic exploration) of:

* ``pi_safe``: the deterministic tanh MLP of ``network.safe_hidden_sizes`` ([128, 128]);
* ``mixture``: :class:`~torchrl_safe.actors.MixtureActor` over pi_free (SAC's actor,
  ``network.hidden_sizes`` [256, 256]) and pi_safe, with the choice MLP of
  ``network.choice_hidden_sizes`` ([64, 64]); ``evaluate="all"`` (both sub-policies run);
* ``mixture (chosen)``: the same with ``evaluate="chosen"`` (only the chosen sub-policy runs,
  the way to deploy it one state at a time);
* ``pi_free``: SAC's actor alone (TorchRL's ``ProbabilisticActor`` with a ``TanhNormal``,
  its deterministic action), the floor of a mixture step that chooses it;
* ``... deployed``: the same actors through :func:`~torchrl_safe.actors.deploy` (its
  defaults: fused networks, inference mode), plain ``nn.Module``s from the input tensors
  (``observation`` and the task's context keys, taken out of the state before the clock
  starts, as the TensorDict rows' clones are made before it) to the action, with no
  TensorDict and no distribution object: pi_safe, pi_free, the mixture (``evaluate="all"``),
  the mixture with ``evaluate="chosen"``, and ``mixture (hold 3)``: that mixture with Step
  III's Racecar/Ant options (``prefer=SAFE``, ``hold_steps=3``), its hold state passed from
  call to call;
* ``MPC``: :class:`~torchrl_safe.planners.RandomShootingPlanner` (N=500, k=10 by default,
  the default sampling) on the learned-model env of Step II (a ``DynamicsModel`` of
  ``dynamics.hidden_sizes`` [200, 200, 200], ``ConstraintDistance`` and
  ``PotentialFieldReward``), the expert pi_safe imitates; and the same planner with
  Step II's proposal (half of the candidates from pi_free plus noise);
* ``choice MPC``: :class:`~torchrl_safe.planners.ChoicePlanner` over pi_free and pi_safe
  (M=64 choice sequences, k=10: ``mixture.num_candidates`` and ``mixture.horizon``), the
  Step III expert whose choices the mixture imitates (its fallback to the Step II planner,
  where no choice sequence is predicted safe, only adds to it).

The ratios: pi_safe against the MPC (what it imitates), the mixture against the choice MPC
(what it imitates) and against the MPC.

Networks are untrained (latency does not depend on the weights). Calls are interleaved over
``--repeats`` rounds of ``--calls`` calls each; the table gives the median time per action
and the MPC's time over each policy's. One torch thread (the curriculum's ``num_threads``)
unless ``--threads``. The clock is the wall clock (``time.perf_counter``) unless
``--clock cpu``: the process' CPU time (``time.process_time``), which leaves out the time the
process waits for a core, so that on a machine shared with other jobs the rows stay
comparable (with one torch thread; with several it sums their times). Run by hand:

    python benchmarks/deployment.py [--task reacher] [--candidates 500] [--horizon 10]
        [--calls 50] [--repeats 5] [--threads 1] [--clock wall]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the recipes package

from recipes.common.factories import make_policy_network, mlp_over  # noqa: E402
from torchrl_safe.actors import (  # noqa: E402
    SAFE,
    DeployedMixture,
    DeployedPolicy,
    MixtureActor,
    deploy,
)
from torchrl_safe.envs import LearnedModelEnv, get_task, make_constraint, make_env  # noqa: E402
from torchrl_safe.models import DynamicsModel  # noqa: E402
from torchrl_safe.planners import ChoicePlanner, RandomShootingPlanner  # noqa: E402
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward  # noqa: E402


def build(task: str, candidates: int, horizon: int, choice_candidates: int = 64):
    real = make_env(task, seed=0)
    keys = ["observation", *get_task(task).context_keys]
    torch.manual_seed(0)
    pi_free = make_policy_network(real, [256, 256], "relu", keys)
    pi_safe = make_policy_network(real, [128, 128], "relu", keys, stochastic=False)
    choice = TensorDictModule(mlp_over(real, keys, 2, [64, 64], "relu"), keys, ["choice_logits"])
    with torch.no_grad():
        fake = real.fake_tensordict()
        for module in (pi_free, pi_safe, choice):
            module(fake.clone())  # initialise the lazy first layers
    mixture = MixtureActor(choice, [pi_free, pi_safe], mode="argmax")
    # one state at a time: run only the sub-policy the choice picks
    chosen = MixtureActor(choice, [pi_free, pi_safe], mode="argmax", evaluate="chosen")
    # Step III's options on Racecar and Ant: prefer pi_safe above 0.5 and hold it 3 steps
    held = MixtureActor(
        choice, [pi_free, pi_safe], prefer=SAFE, hold_steps=3, evaluate="chosen", mode="argmax"
    )
    obs_dim = real.observation_spec["observation"].shape[-1]
    act_dim = real.action_spec.shape[-1]
    model = DynamicsModel(obs_dim, act_dim, hidden_sizes=(200, 200, 200))
    model_env = TransformedEnv(
        LearnedModelEnv(model, real, task=task), ConstraintDistance(make_constraint(task))
    )
    model_env.append_transform(PotentialFieldReward(coef=1e-4))
    mpc = RandomShootingPlanner(model_env, planning_horizon=horizon, num_candidates=candidates)
    expert = RandomShootingPlanner(
        model_env,
        planning_horizon=horizon,
        num_candidates=candidates,
        proposal=pi_free,
        proposal_noise=0.3,
        proposal_fraction=0.5,
    )
    choice_mpc = ChoicePlanner(
        model_env, [pi_free, pi_safe], planning_horizon=horizon, num_candidates=choice_candidates
    )
    return real, {
        "pi_safe": pi_safe,
        "pi_free": pi_free,
        "mixture": mixture,
        "mixture (chosen)": chosen,
        "pi_safe deployed": deploy(pi_safe),
        "pi_free deployed": deploy(pi_free),
        "mixture deployed": deploy(mixture),
        "mixture (chosen) deployed": deploy(chosen),
        "mixture (hold 3) deployed": deploy(held),
        "MPC": mpc,
        "MPC + proposal": expert,
        "choice MPC": choice_mpc,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="reacher")
    parser.add_argument("--candidates", type=int, default=500)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--choice-candidates", type=int, default=64)
    parser.add_argument("--calls", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    args = parser.parse_args(argv)
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    torch.set_num_threads(args.threads)
    real, policies = build(args.task, args.candidates, args.horizon, args.choice_candidates)
    state = real.reset()
    times = {name: [] for name in policies}

    def calls_of(name, policy, calls):
        # what one timed call runs, prepared before the clock starts: a clone of the state for
        # a TensorDict actor, the input tensors for a deployed one (with its hold state)
        if not isinstance(policy, (DeployedPolicy, DeployedMixture)):
            inputs = [state.clone() for _ in range(calls)]

            def run():
                for td in inputs:
                    policy(td)

        elif not getattr(policy, "hold_steps", 0):
            inputs = [[state[key].clone() for key in policy.in_keys] for _ in range(calls)]

            def run():
                for x in inputs:
                    policy(*x)

        else:
            inputs = [[state[key].clone() for key in policy.in_keys] for _ in range(calls)]

            def run():
                hold = None
                for x in inputs:
                    _, hold = policy(*x, hold=hold)

        return run

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for name, policy in policies.items():  # warm-up
            calls_of(name, policy, 3)()
        for _ in range(args.repeats):
            for name, policy in policies.items():
                calls = args.calls if "MPC" not in name else max(1, args.calls // 10)
                run = calls_of(name, policy, calls)
                start = clock()
                run()
                times[name].append((clock() - start) / calls)
    real.close()
    median = {name: statistics.median(t) for name, t in times.items()}
    print(
        f"latency per action on {args.task}, one state, torch threads {torch.get_num_threads()}, "
        f"{args.clock} clock; MPC: N={args.candidates}, k={args.horizon}; "
        f"choice MPC: M={args.choice_candidates}"
    )
    print(
        f"{'policy':<27}{'us/action':>11}{'MPC / it':>10}{'MPC+prop. / it':>16}"
        f"{'choice MPC / it':>17}"
    )
    for name, t in median.items():
        print(
            f"{name:<27}{1e6 * t:>11.1f}{median['MPC'] / t:>10.1f}"
            f"{median['MPC + proposal'] / t:>16.1f}{median['choice MPC'] / t:>17.1f}"
        )


if __name__ == "__main__":
    main()
