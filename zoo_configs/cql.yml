# CQL (Kumar et al. 2020) with ROAD hyper-parameters in rl-zoo3's format (top-level keys are environment ids).
#
#   python -m sb3_road.zoo train --algo cql --env sb3_road/AntMaze-Large-Eval-v0 -conf zoo_configs/cql.yml \
#       --gym-packages sb3_road.envs --eval-freq 10000 --eval-episodes 20
#   sb3-road train zoo_configs/cql.yml --env sb3_road/AntMaze-Large-Eval-v0 --algo cql
#
# Shared values: the ROAD paper's Table 1 (batch 256, buffer 1e6, discount 0.99, policy lr 1e-4, Q lr 3e-4,
# orthogonal init, policy 256-256, Q 256-256-256-256, CQL min-Q weight 5.0, target action gap 0.8).
# Per domain: the Cal-QL authors' scripts (antmaze: min-Q weight 5 with the Lagrange gap 0.8, reward scale 10 and
# bias -5; adroit-binary: min-Q weight 1, 512-wide networks, 20k offline steps; kitchen: min-Q weight 5, mixing 0.25).
# Step counts: the paper's Appendix A (antmaze 1M offline + 1M online, adroit 20k + 1M, kitchen 500k + 1.25M).
# `n_timesteps` counts the online environment steps; `offline_steps` the offline gradient steps that
# `learn()` runs first. The mixing strategy is a callback: `spec` takes any mixing spec (road, road:c=0.5,
# fixed:0.3, decreasing, uniform, discounted-ucb, sliding-window-ucb, delayed-ucb); for the Buffer baseline
# drop the callback and add mode='buffer' to replay_buffer_kwargs.
# Real D4RL datasets (D4RL/...) must be in the local Minari store; the sb3_road/... datasets are made here
# with `sb3-road collect TASK`. Small CPU presets that finish in minutes: zoo_configs/cql-cpu.yml.

# Anchors (not environment ids; rl-zoo3 only reads the entry of the --env id).
shared: &shared
  policy: MlpPolicy
  batch_size: 256
  buffer_size: 1000000
  gamma: 0.99
  tau: 0.005
  learning_starts: 0
  # the Cal-QL authors' online loop: collect one whole episode, then one gradient step per step collected
  train_freq: [1, episode]
  gradient_steps: -1
  actor_learning_rate: !!float 1e-4
  critic_learning_rate: !!float 3e-4
  cql_n_actions: 10
  cql_importance_sample: true
  cql_temp: 1.0
  cql_min_q_weight: 5.0
  cql_target_action_gap: 0.8
  backup_entropy: false
  replay_buffer_class: MixedReplayBuffer
  callback:
    - sb3_road.zoo.MixingSpecCallback:
        spec: road

antmaze: &antmaze
  <<: *shared
  n_timesteps: !!float 1e6
  offline_steps: 1000000
  cql_lagrange: true
  cql_max_target_backup: true
  reward_scale: 10.0
  reward_bias: -5.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256, 256, 256]), orthogonal_init=True)"

adroit_binary: &adroit_binary
  <<: *shared
  n_timesteps: !!float 1e6
  offline_steps: 20000
  cql_min_q_weight: 1.0
  cql_lagrange: false
  policy_kwargs: "dict(net_arch=dict(pi=[512, 512], qf=[512, 512, 512]), orthogonal_init=True)"

kitchen: &kitchen
  <<: *shared
  n_timesteps: !!float 1.25e6
  offline_steps: 500000
  cql_min_q_weight: 5.0
  cql_lagrange: false
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256, 256, 256]), orthogonal_init=True)"

locomotion: &locomotion
  <<: *shared
  n_timesteps: !!float 1e6
  offline_steps: 1000000
  cql_lagrange: false
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256, 256, 256]), orthogonal_init=True)"

sb3_road/AntMaze-Large-Eval-v0:
  <<: *antmaze
  replay_buffer_kwargs: "dict(dataset='D4RL/antmaze/large-diverse-v1', offline_fraction=0.5)"
sb3_road/AntMaze-Medium-Eval-v0:
  <<: *antmaze
  replay_buffer_kwargs: "dict(dataset='D4RL/antmaze/medium-diverse-v1', offline_fraction=0.5)"
sb3_road/AntMaze-UMaze-Eval-v0:
  <<: *antmaze
  replay_buffer_kwargs: "dict(dataset='D4RL/antmaze/umaze-diverse-v1', offline_fraction=0.5)"
sb3_road/PointMaze-Large-Eval-v0:
  <<: *antmaze
  replay_buffer_kwargs: "dict(dataset='sb3_road/pointmaze-large-diverse-v0', offline_fraction=0.5)"
sb3_road/PointMaze-Medium-Eval-v0:
  <<: *antmaze
  replay_buffer_kwargs: "dict(dataset='sb3_road/pointmaze-medium-diverse-v0', offline_fraction=0.5)"
sb3_road/PointMaze-UMaze-Eval-v0:
  <<: *antmaze
  replay_buffer_kwargs: "dict(dataset='sb3_road/pointmaze-umaze-diverse-v0', offline_fraction=0.5)"
sb3_road/door-binary-v0:
  <<: *adroit_binary
  replay_buffer_kwargs: "dict(dataset='sb3_road/door-cloned-v0', offline_fraction=0.5)"
sb3_road/pen-binary-v0:
  <<: *adroit_binary
  replay_buffer_kwargs: "dict(dataset='sb3_road/pen-cloned-v0', offline_fraction=0.5)"
sb3_road/relocate-binary-v0:
  <<: *adroit_binary
  replay_buffer_kwargs: "dict(dataset='sb3_road/relocate-cloned-v0', offline_fraction=0.5)"
# Cal-QL's kitchen baseline mixes a fixed 0.25: use spec fixed:0.25 for it; ROAD starts from 0.25.
sb3_road/kitchen-mixed-v0:
  <<: *kitchen
  replay_buffer_kwargs: "dict(dataset='D4RL/kitchen/mixed-v2', offline_fraction=0.25)"
sb3_road/kitchen-v0:
  <<: *kitchen
  replay_buffer_kwargs: "dict(dataset='D4RL/kitchen/complete-v2', offline_fraction=0.25)"
HalfCheetah-v5:
  <<: *locomotion
  replay_buffer_kwargs: "dict(dataset='sb3_road/halfcheetah-medium-replay-v0', offline_fraction=0.5)"
