"""Renders one picture per task for the docs: docs/_static/task_<name>.png.

Each picture is the ``rgb_array`` frame of the constrained task after some steps of its
scripted policy that heads for the unsafe region. Run: ``python docs/scripts/render_tasks.py``.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from torchrl_safe.envs import TASKS, make_gym_env  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "_static"


def main(steps: int = 25):
    for name, spec in sorted(TASKS.items()):
        env = make_gym_env(name, render_mode="rgb_array")
        obs, _ = env.reset(seed=3)
        for _ in range(steps):
            obs, *_ = env.step(spec.unsafe_demo(env.unwrapped, obs))
        frame = env.render()
        env.close()
        plt.imsave(OUT / f"task_{name}.png", frame)
        print("wrote", OUT / f"task_{name}.png")


if __name__ == "__main__":
    main()
