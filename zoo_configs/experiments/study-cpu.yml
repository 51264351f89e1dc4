# A sweep form of the study's main block (issue 10). The study's committed results (benchmarks/study/) come from
# benchmarks/study/run_study.py with protocol.yml's `cpu` preset instead, which sets its own steps and networks.
# Like it, this grid pre-trains each (task, seed) once and fine-tunes every method from that model
# (`pretraining: shared`: 30 pre-training trials, then the 330 runs).
# Cal-QL on the six local tasks, the paper's baselines, ROAD as printed (`road:bonus=paper`)
# and ROAD with UCB1's logarithmic bonus (`road:bonus=ucb1`, what `road` means), 5 seeds: 6 x 11 x 5 = 330 runs.
# The step counts and network sizes are zoo_configs/calql-cpu.yml's; the study's protocol sets its own in `params`.
# The datasets are made here first:
#   sb3-road collect pointmaze-medium-diverse pointmaze-large-diverse door-cloned relocate-cloned pen-cloned door-cloned-low
#   sb3-road sweep zoo_configs/experiments/study-cpu.yml            # embedded Ray on this machine's cores
# Results: runs/sweeps/study-cpu/{results.csv,figures/,runs/<trial>/}.
base: ../calql-cpu.yml
name: study-cpu
pretraining: shared
params:
  eval_every: 500
  eval_episodes: 20
axes:
  task:
    - {env: sb3_road/PointMaze-Medium-Eval-v0, dataset: sb3_road/pointmaze-medium-diverse-v0}
    - {env: sb3_road/PointMaze-Large-Eval-v0, dataset: sb3_road/pointmaze-large-diverse-v0}
    - {env: sb3_road/door-binary-v0, dataset: sb3_road/door-cloned-v0}
    - {env: sb3_road/relocate-binary-v0, dataset: sb3_road/relocate-cloned-v0}
    - {env: sb3_road/pen-binary-v0, dataset: sb3_road/pen-cloned-v0}
    - {env: sb3_road/door-binary-v0, dataset: sb3_road/door-cloned-low-v0}
  algo: [calql]  # the protocol adds CQL on two tasks (a second grid file, base ../cql-cpu.yml)
  mixing: [fixed:0.0, fixed:0.1, fixed:0.2, fixed:0.3, fixed:0.4, fixed:0.5, buffer, decreasing, uniform,
           "road:bonus=paper", "road:bonus=ucb1"]
  seed: [0, 1, 2, 3, 4]
