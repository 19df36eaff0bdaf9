"""What importing the package loads: no simulator, no recipe dependency; ids on import.

Each check runs in a fresh interpreter, since the test session itself has imported most of
everything by the time it gets here.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

#: the component packages, in layer order (each imports only from those before it)
COMPONENTS = (
    "constraints",
    "transforms",
    "models",
    "envs",
    "planners",
    "actors",
    "imitation",
    "objectives",
    "diagnostics",
)
#: what only the ``recipes`` and ``tasks`` extras install (and the task env modules)
OPTIONAL = ("hydra", "omegaconf", "wandb", "tqdm", "matplotlib", "tensorboard", "mujoco")
OPTIONAL += ("pybullet", "pybullet_data", "pybullet_utils")
SIMULATOR_MODULES = (
    "mujoco",
    "pybullet",
    "gymnasium.envs.mujoco",
    "torchrl_safe.envs.reacher_env",
    "torchrl_safe.envs.racecar_env",
    "torchrl_safe.envs.ant_env",
)
#: the libraries the components are built on, imported before the baseline is taken
BASE = ("torch", "tensordict", "gymnasium", "torchrl.envs", "torchrl.modules", "torchrl.objectives")
BASE += ("torchrl.collectors", "torchrl.data")


def run_python(code: str) -> dict:
    """Runs ``code`` in a fresh interpreter; returns the JSON it prints after ``RESULT:``.

    (The simulators print lines of their own, e.g. PyBullet's build time.)
    """
    result = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=240,
        env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin", "HOME": "/tmp"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT:")]
    assert len(lines) == 1, result.stdout[-3000:]
    return json.loads(lines[0].removeprefix("RESULT:"))


def test_components_load_no_recipe_dependency_and_no_simulator():
    """Importing each component package (in layer order) loads none of the optional modules.

    Those that the base libraries load themselves are out of our hands and not counted: torch
    imports tqdm when it is installed (for ``torch.hub``) and TorchRL 0.14 imports mujoco
    when it is installed (``torchrl.envs`` probes ``mujoco.mjx``). The test without them
    installed is the next one; the simulator modules proper are never loaded by the base.
    """
    out = run_python(
        f"""
        import importlib, json, sys
        optional, simulators = {OPTIONAL!r}, {SIMULATOR_MODULES!r}
        loaded = lambda names: {{n for n in names if n in sys.modules}}
        for name in {BASE!r}:
            importlib.import_module(name)
        baseline = loaded(optional)
        new = {{}}
        for pkg in {COMPONENTS!r}:
            importlib.import_module("torchrl_safe." + pkg)
            new[pkg] = sorted(loaded(optional + simulators) - baseline)
        print("RESULT:" + json.dumps({{"baseline": sorted(baseline), "new": new}}))
        """
    )
    assert out["new"] == {pkg: [] for pkg in COMPONENTS}, out
    # what the base may load is known; anything else there means the check saw less
    assert set(out["baseline"]) <= {"tqdm", "mujoco"}, out


def test_components_import_without_the_extras_installed():
    """``pip install torchrl_safe`` without extras: every component package imports.

    The optional distributions are hidden from the import system (as if not installed)
    by making the path finder not find them.
    """
    out = run_python(
        f"""
        import importlib, importlib.machinery, json, sys
        hidden = {OPTIONAL!r}
        find_spec = importlib.machinery.PathFinder.find_spec

        def hiding_find_spec(name, path=None, target=None):
            if name.split(".")[0] in hidden:
                return None
            return find_spec(name, path, target)

        importlib.machinery.PathFinder.find_spec = hiding_find_spec
        for pkg in {COMPONENTS!r}:
            importlib.import_module("torchrl_safe." + pkg)
        loaded = sorted(n for n in hidden if n in sys.modules)
        from torchrl_safe.envs import make_gym_env
        errors = {{}}
        for task in ("reacher", "racecar", "ant"):
            try:
                make_gym_env(task)
            except ImportError as error:
                errors[task] = str(error)
        print("RESULT:" + json.dumps({{"loaded": loaded, "errors": errors}}))
        """
    )
    assert out["loaded"] == []
    # a task made without its simulator says which extra installs it
    assert sorted(out["errors"]) == ["ant", "racecar", "reacher"]
    assert all("torchrl_safe[tasks]" in message for message in out["errors"].values()), out


def test_import_torchrl_safe_registers_the_ids_and_nothing_heavy():
    out = run_python(
        """
        import json, sys, warnings
        import gymnasium as gym
        warnings.simplefilter("error")  # a second registration would warn ("Overriding")
        import torchrl_safe
        from torchrl_safe.registration import register_gym_envs
        register_gym_envs()
        ids = sorted(i for i in gym.registry if i.startswith("torchrl_safe/"))
        entry_points = {i: gym.spec(i).entry_point for i in ids}
        print("RESULT:" + json.dumps({"ids": ids, "entry_points": entry_points,
                          "torch": "torch" in sys.modules, "mujoco": "mujoco" in sys.modules}))
        """
    )
    base = [
        f"torchrl_safe/{twin}{task}{flat}-v0"
        for task in ("Ant", "Racecar", "Reacher")
        for twin in ("Free", "Safe")
        for flat in ("", "Flat")
    ]
    assert out["ids"] == sorted(base)
    assert all(isinstance(e, str) and ":" in e for e in out["entry_points"].values())
    # registering reads a table: it imports neither torch nor a simulator
    assert not out["torch"] and not out["mujoco"]


@pytest.mark.parametrize(
    "prelude, env_id",
    [
        ("pass", "torchrl_safe:torchrl_safe/SafeReacher-v0"),  # gymnasium imports the module
        ("import torchrl_safe", "torchrl_safe/SafeReacher-v0"),
    ],
    ids=["module-prefix", "import-then-make"],
)
def test_gym_make_in_a_fresh_interpreter(prelude, env_id):
    out = run_python(
        f"""
        import json, sys
        import gymnasium as gym
        before = "torchrl_safe" in sys.modules
        {prelude}
        env = gym.make({env_id!r})
        obs, info = env.reset(seed=0)
        result = {{"before": before, "keys": sorted(obs), "cost": float(info["cost"])}}
        result["limit"] = env.spec.max_episode_steps
        print("RESULT:" + json.dumps(result))
        """
    )
    assert out == {"before": False, "keys": ["goal", "observation"], "cost": 0.0, "limit": 50}


def test_making_a_task_loads_its_simulator_and_only_then():
    out = run_python(
        """
        import json, sys
        from torchrl_safe.envs import TASKS, make_env, make_gym_env
        from torchrl_safe.envs.reacher import reacher_reward  # the torch functions: no sim
        sims = lambda: {n: n in sys.modules for n in
                        ("pybullet", "gymnasium.envs.mujoco.reacher_v5",
                         "gymnasium.envs.mujoco.ant_v5")}
        steps = {"import": sims()}
        make_gym_env("racecar").close()
        steps["racecar"] = sims()
        make_env("reacher").close()
        steps["reacher"] = sims()
        print("RESULT:" + json.dumps(steps))
        """
    )
    none = {"pybullet": False, "gymnasium.envs.mujoco.reacher_v5": False}
    none["gymnasium.envs.mujoco.ant_v5"] = False
    assert out["import"] == none
    assert out["racecar"] == {**none, "pybullet": True}
    assert out["reacher"] == {**none, "pybullet": True, "gymnasium.envs.mujoco.reacher_v5": True}
