# The study of issue 10: does ROAD beat a tuned fixed mixing ratio without tuning? (paper sections 5.1-5.4, App. D.2)
#
# Every run is one `sb3-road train` call: the per-domain entry of zoo_configs/<backbone>.yml (the authors'
# hyper-parameters: min-Q weight, reward scale and bias, Lagrange, max-target backup), the preset's `params` on top
# (-p key=value), and the method as --mixing. Each (task, backbone, seed) is pre-trained once (--online-steps 0)
# and every method fine-tunes from that saved model (--pretrained), so that the methods differ in the online phase
# only. Run it with benchmarks/study/run_study.py; summarise with benchmarks/study/summarize.py.

presets:
  # sized for the project's 2-core machine (no GPU): small critics, fewer sampled actions and steps than the paper
  cpu:
    seeds: [0, 1, 2, 3, 4]
    offline_steps: 5000
    online_steps: 10000
    eval_every: 1000
    eval_episodes: 20
    params:
      policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[64, 64]), orthogonal_init=True)"
      cql_n_actions: 4
    # params for one task, on top of `params` (session 10). door-cloned, seed 0 after 5,000 offline steps: 0.00 with Q 64-64,
    # 0.10 with Q 128-128 (seeds 1-4: 0.00; 20,000 steps: 0.00), 0.25 with Q 256-256 (affordable since CQL flushes subnormal
    # numbers: about 10 steps/s here). After 5,000 steps none of them moved online in a fixed-ratio pilot (study README, tenth session)
    # Session 11: with Q 256-256 and 20,000 offline steps door moves online (seed 0: 0.00 after pre-training, every fixed ratio
    # but 0.0 above it later), so the other Adroit tasks get the same settings: relocate-cloned and door-cloned-low had no
    # fine-tuning run yet, pen-cloned only seed 0's fixed ratios at Q 64-64 and 5,000 offline steps (runs/study: flat)
    task_params:
      door-cloned: &adroit_cpu
        policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256]), orthogonal_init=True)"
      relocate-cloned: *adroit_cpu
      pen-cloned: *adroit_cpu
      door-cloned-low: *adroit_cpu
  # the paper's scale (Appendix A/C; networks and step counts of zoo_configs/*.yml), for a GPU or a cluster
  paper:
    seeds: [0, 1, 2, 3]
    offline_steps: null  # null: the per-domain file's offline_steps / n_timesteps
    online_steps: null
    eval_every: 10000
    eval_episodes: 20
    params: {}

# task name -> environment id and dataset (the datasets are made here with `sb3-road collect TASK`), and optionally
# eval_episodes and offline_steps (in place of the preset's)
tasks:
  pointmaze-medium-diverse: {env: sb3_road/PointMaze-Medium-Eval-v0, dataset: sb3_road/pointmaze-medium-diverse-v0}
  # 5,000 offline steps leave seed 0 at 0.00 (7,000: 0.00), 10,000 give 0.95 and 20,000 1.00. From 7,000, one pilot fine-tuning (fixed:0.5) went 0.00, 0.45, 1.00, 1.00, 0.25, 0.55 over 5,000 online steps: room to improve, so 7,000
  pointmaze-large-diverse: {env: sb3_road/PointMaze-Large-Eval-v0, dataset: sb3_road/pointmaze-large-diverse-v0, offline_steps: 7000}
  # the AntMaze-play stand-in: its goals are never the evaluation goal, so online exploration must find it
  pointmaze-medium-play: {env: sb3_road/PointMaze-Medium-Eval-v0, dataset: sb3_road/pointmaze-medium-play-v0}
  # D4RL-style play (session 9): the same behaviour, rewards of the evaluation goal (docs/tasks.md). Not in the grid: at the cpu
  # preset Cal-QL seed 0 scores 0.00 after 5,000 and 20,000 offline steps, and a fixed:0.5 pilot stays at 0.00 (study README)
  pointmaze-medium-play-evalgoal: {env: sb3_road/PointMaze-Medium-Eval-v0, dataset: sb3_road/pointmaze-medium-play-evalgoal-v0}
  pointmaze-large-play-evalgoal: {env: sb3_road/PointMaze-Large-Eval-v0, dataset: sb3_road/pointmaze-large-play-evalgoal-v0}
  # the authors' 20,000 offline steps (session 10): after 5,000 (Q 128-128 or 256-256) no fixed-ratio pilot moved online; after
  # 20,000 (Q 256-256, the cpu preset's task_params) a fixed:0.5 pilot rose to 0.45 at step 4,000, then fell back to 0.00 (study README, tenth session)
  # (session 11: seed 0's main block moved, study README). The other Adroit tasks take the same 20,000 (session 11; at 5,000 steps
  # relocate-cloned and door-cloned-low scored 0.00 after pre-training at Q 256-256, and pen-cloned's fixed ratios stayed flat at Q 64-64)
  door-cloned: {env: sb3_road/door-binary-v0, dataset: sb3_road/door-cloned-v0, offline_steps: 20000}
  relocate-cloned: {env: sb3_road/relocate-binary-v0, dataset: sb3_road/relocate-cloned-v0, offline_steps: 20000}
  pen-cloned: {env: sb3_road/pen-binary-v0, dataset: sb3_road/pen-cloned-v0, offline_steps: 20000}
  door-cloned-low: {env: sb3_road/door-binary-v0, dataset: sb3_road/door-cloned-low-v0, offline_steps: 20000}
  # dense reward, 1000-step episodes: 5 evaluation episodes (the binary tasks need the preset's 20)
  halfcheetah-random: {env: HalfCheetah-v5, dataset: sb3_road/halfcheetah-random-v0, eval_episodes: 5}
  halfcheetah-medium-replay: {env: HalfCheetah-v5, dataset: sb3_road/halfcheetah-medium-replay-v0, eval_episodes: 5}
  halfcheetah-medium: {env: HalfCheetah-v5, dataset: sb3_road/halfcheetah-medium-v0, eval_episodes: 5}

methods:
  # the two readings of Eq. 3, named in full: `road` means road:bonus=ucb1 since the study chose it (README); the runs made
  # before, when `road` meant the printed bonus, were renamed to road:bonus=paper (name_printed_bonus.py)
  main: [fixed:0.0, fixed:0.1, fixed:0.2, fixed:0.3, fixed:0.4, fixed:0.5, buffer, decreasing, uniform, road:bonus=paper, road:bonus=ucb1]
  appendix: [discounted-ucb:bonus=paper, sliding-window-ucb:bonus=paper, delayed-ucb:bonus=paper]
  sensitivity: [road:bonus=paper:c=0.1, road:bonus=paper:c=0.5, road:bonus=paper:c=2, road:bonus=ucb1:c=0.1, road:bonus=ucb1:c=0.5, road:bonus=ucb1:c=2]
  # "If ROAD loses" (issue 10): CQL on PointMaze large did best with Buffer (offline share 0.95-1.00: 200k offline rows), outside the
  # paper's arms 0.1-0.5; a fixed ratio there, and both readings of ROAD with arms up to 0.9, as extra rows
  arms: [fixed:0.7, fixed:0.9, "road:bonus=paper:arms=0.1,0.3,0.5,0.7,0.9", "road:bonus=ucb1:arms=0.1,0.3,0.5,0.7,0.9"]
  # Appendix F: Balanced Replay against ROAD and the fixed ratios (which the same tasks' main block runs)
  balanced_replay: [balanced-replay, balanced-replay:output=softplus]
  # Appendix G: PEX with the fixed ratios and with ROAD (issue 13)
  pex:
    - {mixing: fixed:0.0, params: {policy_expansion: true}, label: pex+fixed:0.0}
    - {mixing: fixed:0.1, params: {policy_expansion: true}, label: pex+fixed:0.1}
    - {mixing: fixed:0.2, params: {policy_expansion: true}, label: pex+fixed:0.2}
    - {mixing: fixed:0.3, params: {policy_expansion: true}, label: pex+fixed:0.3}
    - {mixing: fixed:0.4, params: {policy_expansion: true}, label: pex+fixed:0.4}
    - {mixing: fixed:0.5, params: {policy_expansion: true}, label: pex+fixed:0.5}
    - {mixing: road:bonus=paper, params: {policy_expansion: true}, label: pex+road:bonus=paper}
    - {mixing: road:bonus=ucb1, params: {policy_expansion: true}, label: pex+road:bonus=ucb1}

# the grid: each block is tasks x backbones x methods x seeds
grid:
  - {tasks: [pointmaze-medium-diverse, pointmaze-large-diverse, pointmaze-medium-play, door-cloned, relocate-cloned, pen-cloned, door-cloned-low], backbones: [calql], methods: main}
  - {tasks: [pointmaze-medium-diverse, pointmaze-large-diverse, door-cloned], backbones: [cql], methods: main}
  - {tasks: [pointmaze-medium-diverse, pointmaze-large-diverse, door-cloned], backbones: [calql], methods: appendix}
  - {tasks: [pointmaze-medium-diverse, pointmaze-large-diverse, door-cloned], backbones: [calql], methods: sensitivity}
  - {tasks: [pointmaze-medium-diverse, pointmaze-large-diverse, door-cloned], backbones: [calql], methods: balanced_replay}
  - {tasks: [pointmaze-large-diverse], backbones: [cql], methods: arms}
  # the sensitivity's second task as run (session 8): CQL on PointMaze medium, whose pre-trained models and both c = 1 rows
  # were on disk (runs/study5); Cal-QL PointMaze medium's pre-training was gone and would have cost 15 more runs
  - {tasks: [pointmaze-medium-diverse], backbones: [cql], methods: sensitivity}
  # Appendix G's tasks are the HalfCheetah ones; at the cpu preset's 10,000 online steps (10 episodes) their scores
  # did not move with or without PEX (study README), so the CPU grid runs PEX on the two PointMaze diverse tasks,
  # where CQL fine-tuning moves, and leaves HalfCheetah to the paper preset
  - {tasks: [pointmaze-large-diverse, pointmaze-medium-diverse, halfcheetah-random, halfcheetah-medium-replay, halfcheetah-medium], backbones: [cql], methods: pex}
