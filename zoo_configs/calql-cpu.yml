# Small CPU presets of zoo_configs/calql.yml (Cal-QL): same structure, tiny networks and step counts, so that
# a run finishes on 2 CPU cores in a few minutes. They check that everything runs; their scores mean little.
#
#   sb3-road collect pointmaze-umaze-diverse --steps 20000
#   python -m sb3_road.zoo train --algo calql --env sb3_road/PointMaze-UMaze-Eval-v0 -conf zoo_configs/calql-cpu.yml \
#       --gym-packages sb3_road.envs --eval-freq 1000 --eval-episodes 5

tiny: &tiny
  policy: MlpPolicy
  n_timesteps: 3000
  offline_steps: 1000
  batch_size: 64
  buffer_size: 100000
  gamma: 0.99
  tau: 0.005
  learning_starts: 0
  # the Cal-QL authors' online loop: collect one whole episode, then one gradient step per step collected
  train_freq: [1, episode]
  gradient_steps: -1
  actor_learning_rate: !!float 1e-4
  critic_learning_rate: !!float 3e-4
  cql_n_actions: 4
  cql_min_q_weight: 5.0
  cql_target_action_gap: 0.8
  replay_buffer_class: MixedReplayBuffer
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[64, 64]), orthogonal_init=True)"
  callback:
    - sb3_road.zoo.MixingSpecCallback:
        spec: road
        update_every_steps: 250

tiny_antmaze: &tiny_antmaze
  <<: *tiny
  cql_lagrange: true
  reward_scale: 10.0
  reward_bias: -5.0

tiny_adroit: &tiny_adroit
  <<: *tiny
  offline_steps: 500
  cql_min_q_weight: 1.0
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[64, 64, 64]), orthogonal_init=True)"

sb3_road/AntMaze-Large-Eval-v0:
  <<: *tiny_antmaze
  replay_buffer_kwargs: "dict(dataset='D4RL/antmaze/large-diverse-v1', offline_fraction=0.5)"
sb3_road/AntMaze-Medium-Eval-v0:
  <<: *tiny_antmaze
  replay_buffer_kwargs: "dict(dataset='D4RL/antmaze/medium-diverse-v1', offline_fraction=0.5)"
sb3_road/AntMaze-UMaze-Eval-v0:
  <<: *tiny_antmaze
  replay_buffer_kwargs: "dict(dataset='D4RL/antmaze/umaze-diverse-v1', offline_fraction=0.5)"
sb3_road/PointMaze-Large-Eval-v0:
  <<: *tiny_antmaze
  replay_buffer_kwargs: "dict(dataset='sb3_road/pointmaze-large-diverse-v0', offline_fraction=0.5)"
sb3_road/PointMaze-Medium-Eval-v0:
  <<: *tiny_antmaze
  replay_buffer_kwargs: "dict(dataset='sb3_road/pointmaze-medium-diverse-v0', offline_fraction=0.5)"
sb3_road/PointMaze-UMaze-Eval-v0:
  <<: *tiny_antmaze
  replay_buffer_kwargs: "dict(dataset='sb3_road/pointmaze-umaze-diverse-v0', offline_fraction=0.5)"
sb3_road/door-binary-v0:
  <<: *tiny_adroit
  replay_buffer_kwargs: "dict(dataset='sb3_road/door-cloned-v0', offline_fraction=0.5)"
sb3_road/pen-binary-v0:
  <<: *tiny_adroit
  replay_buffer_kwargs: "dict(dataset='sb3_road/pen-cloned-v0', offline_fraction=0.5)"
sb3_road/relocate-binary-v0:
  <<: *tiny_adroit
  replay_buffer_kwargs: "dict(dataset='sb3_road/relocate-cloned-v0', offline_fraction=0.5)"
sb3_road/kitchen-mixed-v0:
  <<: *tiny
  replay_buffer_kwargs: "dict(dataset='D4RL/kitchen/mixed-v2', offline_fraction=0.25)"
sb3_road/kitchen-v0:
  <<: *tiny
  replay_buffer_kwargs: "dict(dataset='D4RL/kitchen/complete-v2', offline_fraction=0.25)"
HalfCheetah-v5:
  <<: *tiny
  replay_buffer_kwargs: "dict(dataset='sb3_road/halfcheetah-medium-replay-v0', offline_fraction=0.5)"
