# Figure 3 of the paper: Cal-QL with each offline-data replay method, at the paper's scale.
#
# 7 tasks x 10 methods x 4 seeds = 280 runs, fine-tuned from 7 x 4 = 28 offline pre-trainings (`pretraining: shared`:
# the 10 methods of a task and seed start from one pre-trained model, as in the study). The step counts are the paper's (Appendix A), from zoo_configs/calql.yml:
# AntMaze 1M offline gradient steps + 1M online env steps, Adroit 20k + 1M, kitchen 500k + 1.25M.
# The D4RL datasets must already be in the local Minari store (nothing is downloaded); the Adroit binary
# datasets are made here: sb3-road collect door-cloned relocate-cloned pen-cloned.
#
#   ray start --head                                   # on the head node; `ray start --address HEAD:6379` on the others
#   sb3-road sweep zoo_configs/experiments/paper-fig3-calql.yml --address auto --cpus-per-trial 2 --gpus-per-trial 0.25
#
# Results: runs/sweeps/paper-fig3-calql/{results.csv,figures/curves.png,figures/aggregate.png,runs/<trial>/}.
base: ../calql.yml
name: paper-fig3-calql
pretraining: shared
params:
  eval_every: 10000
  eval_episodes: 20
axes:
  task:
    - {env: sb3_road/AntMaze-Large-Eval-v0, dataset: D4RL/antmaze/large-diverse-v1}
    - {env: sb3_road/AntMaze-Large-Eval-v0, dataset: D4RL/antmaze/large-play-v1}
    - {env: sb3_road/kitchen-v0, dataset: D4RL/kitchen/complete-v2}
    - {env: sb3_road/kitchen-mixed-v0, dataset: D4RL/kitchen/mixed-v2}
    - {env: sb3_road/door-binary-v0, dataset: sb3_road/door-cloned-v0}
    - {env: sb3_road/relocate-binary-v0, dataset: sb3_road/relocate-cloned-v0}
    - {env: sb3_road/pen-binary-v0, dataset: sb3_road/pen-cloned-v0}  # the appendix's Figure 12
  algo: [calql]
  mixing: [fixed:0.0, fixed:0.1, fixed:0.2, fixed:0.3, fixed:0.4, fixed:0.5, buffer, decreasing, uniform, road]
  seed: [0, 1, 2, 3]
