# Worst-case disturbance search (SPEC §13): python experiments/worstcase.py (experiments/worstcase.py).
# Shared settings (model, formation, solver, weights) come from config.yaml. Chunked through the
# results store: rerun with hydra.run.dir=<the run dir> to resume an interrupted run.
defaults:
  - config
  - _self_

scenario: [nominal, robust]
gamma: [10.0, 25.0]
t_stop: 10.0           # simulated time of every run (s); the damage integrates over it
chunk_size: 8          # study points per chunk (each finished chunk is stored)
plots: true            # worst_disturbance.png, damage_vs_gamma.png
worstcase:
  damage: tracking     # tracking (Ts sum (s-r)'W(s-r), summed over agents) | final_error | min_distance
  state_weight: null   # W of the damage; null = the model's Q (thesis: [10000, 500, 200])
  intervals: 10        # K piecewise-constant intervals over the run
  shared: true         # one profile for every agent (false: one per agent)
  restarts: 4          # random starting profiles per point (batched by vmap)
  iterations: 30       # projected Adam steps per restart
  learning_rate: 0.1   # Adam step in units of the bound w_bar (cosine decay to a tenth)
  init_from_mc: true   # restart 0 starts from the point's worst Monte-Carlo draw
  mc_samples: 64       # Monte-Carlo constant draws (seeds 0..n-1) scored for comparison
  seed: 0              # of the random restarts
  eval_batch: 32       # (point, disturbance) pairs per compiled evaluation call

hydra:
  run:
    dir: outputs/worstcase/${now:%Y-%m-%d_%H-%M-%S}
