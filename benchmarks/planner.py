"""Milliseconds per planning call: RandomShootingPlanner vs TorchRL's CEMPlanner and MPPIPlanner.

All planners run on the same transformed LearnedModelEnv (ConstraintDistance and
PotentialFieldReward on top, as in Step II of the curriculum) with the same model, an MLP
obs+act -> 200 -> 200 -> 200 -> obs; CEM with optim_steps=1, top_k=1 and MPPI with
optim_steps=1 do the same model work as one random-shooting call. "bare MLP" is the time of
k forwards of a plain ``nn.Sequential`` of ``nn.Linear`` and ``nn.ReLU`` layers of the model's
sizes on [N, obs+act] inputs (no normalisation, no reward): the floor for any planner.
Every configuration is timed in one run, alternating the planners, median of --repeats calls.
Random shooting imagines through LearnedModelEnv's batched hook (``imagine_transitions``, the
two transforms applied once on all ``N x k`` transitions); CEM and MPPI through ``env.rollout``.

    python benchmarks/planner.py [--repeats 5] [--tasks reacher ant] [--candidates 500 1000]
        [--horizons 10 20] [--hidden 200 200 200] [--threads T] [--no-mppi]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.modules.planners import CEMPlanner, MPPIPlanner
from torchrl.objectives.value import TD0Estimator

from torchrl_safe.envs import LearnedModelEnv, make_constraint, make_env
from torchrl_safe.models import DynamicsModel
from torchrl_safe.planners import RandomShootingPlanner
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward


def model_env(task: str, hidden_sizes=(200, 200, 200)):
    real = make_env(task, seed=0)
    obs_dim = real.observation_spec["observation"].shape[-1]
    act_dim = real.action_spec.shape[-1]
    model = DynamicsModel(obs_dim, act_dim, hidden_sizes=tuple(hidden_sizes))
    env = TransformedEnv(
        LearnedModelEnv(model, real, task=task), ConstraintDistance(make_constraint(task))
    )
    env.append_transform(PotentialFieldReward(coef=1e-3))
    return real, env, model


def bare_mlp(model: DynamicsModel) -> torch.nn.Sequential:
    """A plain MLP with the model's layer sizes: Linear, ReLU, ..., Linear."""
    sizes = (model.input_dim, *model.hidden_sizes, model.observation_dim)
    layers = []
    for i in range(len(sizes) - 1):
        layers += [torch.nn.Linear(sizes[i], sizes[i + 1]), torch.nn.ReLU()]
    return torch.nn.Sequential(*layers[:-1])


def time_call(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--tasks", nargs="+", default=["reacher", "ant"])
    parser.add_argument("--candidates", nargs="+", type=int, default=[500, 1000])
    parser.add_argument("--horizons", nargs="+", type=int, default=[10, 20])
    parser.add_argument("--hidden", nargs="+", type=int, default=[200, 200, 200])
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--no-mppi", action="store_true", help="skip MPPIPlanner")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    header = (
        f"{'task':<8}{'N':>6}{'k':>4}{'bare MLP':>10}{'random shooting':>17}{'CEM':>9}"
        f"{'MPPI':>9}{'CEM / RS':>10}{'RS / MLP':>10}"
    )
    print(f"ms per planning call, torch threads = {torch.get_num_threads()}")
    print(header)
    print("-" * len(header))
    for task in args.tasks:
        real, env, model = model_env(task, args.hidden)
        state = real.reset()
        obs_dim = model.observation_dim
        for n in args.candidates:
            for k in args.horizons:
                rs = RandomShootingPlanner(env, planning_horizon=k, num_candidates=n)
                cem = CEMPlanner(env, k, optim_steps=1, num_candidates=n, top_k=1)
                value = TensorDictModule(
                    torch.nn.Linear(obs_dim, 1), in_keys=["observation"], out_keys=["state_value"]
                )
                mppi = MPPIPlanner(
                    env, TD0Estimator(gamma=0.99, value_network=value), 1.0, k, 1, n, 1
                )
                x = torch.randn(n, model.input_dim)
                mlp = bare_mlp(model)

                @torch.no_grad()
                def bare(x=x, k=k, mlp=mlp):
                    for _ in range(k):
                        mlp(x)

                def plan(planner, state=state):
                    with torch.no_grad():
                        planner(state.clone())

                row = {"MLP": [], "RS": [], "CEM": [], "MPPI": []}
                for _ in range(args.repeats):  # alternate so that machine noise spreads evenly
                    row["MLP"].append(time_call(bare, 1))
                    row["RS"].append(time_call(lambda rs=rs: plan(rs), 1))
                    row["CEM"].append(time_call(lambda cem=cem: plan(cem), 1))
                    if not args.no_mppi:
                        row["MPPI"].append(time_call(lambda mppi=mppi: plan(mppi), 1))
                    else:
                        row["MPPI"].append(float("nan"))
                m = {key: statistics.median(v) for key, v in row.items()}
                print(
                    f"{task:<8}{n:>6}{k:>4}{m['MLP']:>10.1f}{m['RS']:>17.1f}{m['CEM']:>9.1f}"
                    f"{m['MPPI']:>9.1f}{m['CEM'] / m['RS']:>10.2f}{m['RS'] / m['MLP']:>10.2f}"
                )
        real.close()


if __name__ == "__main__":
    main()
