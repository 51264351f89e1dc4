# The study's main block (issue 10) as a sweep: benchmarks/study/protocol.yml's `cpu` preset, Cal-QL block of the
# main methods. Each cell resolves to the configuration of the `sb3-road train` run that
# benchmarks/study/run_study.py makes for it (tests/test_sweep.py checks it, cell by cell): the per-domain entry of
# zoo_configs/calql.yml (the authors' hyper-parameters), the preset's steps and networks on top, and like it each
# (task, seed) is pre-trained once and every method fine-tunes from that model (`pretraining: shared`).
# 7 tasks x 11 methods x 5 seeds = 385 runs from 35 pre-trainings; the study's committed results come from
# run_study.py (one code version per block, see benchmarks/study/README.md).
# The datasets are made here first:
#   for t in pointmaze-medium-diverse pointmaze-large-diverse pointmaze-medium-play door-cloned relocate-cloned \
#            pen-cloned door-cloned-low; do sb3-road collect $t; done
#   sb3-road sweep zoo_configs/experiments/study-cpu.yml            # embedded Ray on this machine's cores
# Results: runs/sweeps/study-cpu/{results.csv,figures/,runs/<trial>/,pretrain/<pre-training>/}.
base: ../calql.yml
name: study-cpu
pretraining: shared
params:
  offline_steps: 5000
  online_steps: 10000
  eval_every: 1000
  eval_episodes: 20
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[64, 64]), orthogonal_init=True)"
  cql_n_actions: 4
axes:
  task:
    - {env: sb3_road/PointMaze-Medium-Eval-v0, dataset: sb3_road/pointmaze-medium-diverse-v0}
    - {env: sb3_road/PointMaze-Large-Eval-v0, dataset: sb3_road/pointmaze-large-diverse-v0, offline_steps: 7000}
    - {env: sb3_road/PointMaze-Medium-Eval-v0, dataset: sb3_road/pointmaze-medium-play-v0}
    # the Adroit tasks: the authors' 20,000 offline steps and Q 256-256 (the preset's task_params)
    - &adroit {env: sb3_road/door-binary-v0, dataset: sb3_road/door-cloned-v0, offline_steps: 20000,
               policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256]), orthogonal_init=True)"}
    - {<<: *adroit, env: sb3_road/relocate-binary-v0, dataset: sb3_road/relocate-cloned-v0}
    - {<<: *adroit, env: sb3_road/pen-binary-v0, dataset: sb3_road/pen-cloned-v0}
    - {<<: *adroit, dataset: sb3_road/door-cloned-low-v0}
  algo: [calql]  # the protocol adds CQL on three tasks (a second grid with base ../cql.yml)
  mixing: [fixed:0.0, fixed:0.1, fixed:0.2, fixed:0.3, fixed:0.4, fixed:0.5, buffer, decreasing, uniform,
           "road:bonus=paper", "road:bonus=ucb1"]
  seed: [0, 1, 2, 3, 4]
