# The curriculum against CPO (thesis Figures 4.6 and 4.8). Reads finished run dirs; where one
# is missing or unfinished it runs that recipe (same task and seed) in a subprocess first.
# Run dirs are templates: "{seed}" is replaced by each seed (quote them on the command line:
# 'curriculum.run_dir="/tmp/cur_{seed}"').
seeds: [0]
out_dir: outputs/compare/${env.task}  # the two PNGs and comparison.json
aggregate: mean  # mean (over seeds, min-max range shaded) | per_seed
run_missing: true  # false: a missing run is an error instead
resume: auto  # passed on to the recipes run here: force lets them go on with changed values

env:
  task: reacher  # reacher | racecar | ant

curriculum:
  label: curriculum
  script: recipes/curriculum/curriculum.py
  run_dir: outputs/curriculum/${env.task}_seed{seed}  # the curriculum recipe's default
  overrides: []  # extra hydra overrides when this recipe runs here
  results: null  # or committed results, one stem per seed: read instead of run_dir

baselines:  # the model-free runs drawn against the curriculum
  cpo:
    enabled: true
    label: CPO
    script: recipes/cpo/cpo.py
    run_dir: outputs/cpo/${env.task}_seed{seed}
    overrides: []
    results: null
  ppo_lagrangian:
    enabled: false
    label: PPO-Lagrangian
    script: recipes/ppo_lagrangian/ppo_lagrangian.py
    run_dir: outputs/ppo_lagrangian/${env.task}_seed{seed}
    overrides: []
    results: null

hydra:
  run:
    dir: ${out_dir}/hydra
  job:
    chdir: false
