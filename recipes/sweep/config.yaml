# A recipe over a grid of tasks x seeds, every grid point a Ray task that runs the recipe's own
# script in <sweep_dir>/<folder>/<task>_seed<seed> (see docs/distributed.md). Reruns skip the
# finished points and resume the others.
recipe: curriculum  # curriculum | cpo | ppo_lagrangian | ablation_combined_reward |
                    # ablation_step2_alone | ablation_ppo_switch (in the curriculum's run dirs)
grid:
  task: [reacher]    # task=<name> of every point (its task group: budgets, planner, ...)
  seed: [0, 1, 2]
# hydra overrides given to every point, each quoted, e.g.
#   "overrides=['collector.total_frames=3000','safeguard.rounds=1']"
overrides: []
sweep_dir: outputs/sweep

ray:
  address:  # empty: a new local Ray instance on this machine; auto or ray://<head>:10001: a cluster
  num_cpus:  # CPUs of the local instance (empty: Ray counts this machine's)
  cpus_per_point: 1  # Ray's num_cpus per point: how many run at once (torch threads: the
                     # recipe's own num_threads)
  include_dashboard: false  # the local instance's dashboard (needs ray[default])
  # the points' niceness: Ray starts its workers at 15 (below every other job here); 0 runs
  # them at normal priority; empty: Ray's own setting
  worker_niceness: 0

progress_every_s: 60  # how often the running points are listed while none finishes

hydra:
  run:
    dir: ${sweep_dir}/hydra/${recipe}
  job:
    chdir: false
