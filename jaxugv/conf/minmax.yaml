# Where the min-max game pays (issue 24): python experiments/minmax.py (jaxugv/studies/minmax.py).
# Every regime (starts x players x Tp x damages x w_scales) is one worst-case study (worstcase.*
# keys of config.yaml: the attack) of plain NMPC, the game at gamma = f x the regime's critical
# gamma, and the worst-case-tuned weights (minmax.tuned); in regimes/<name>/ of the run dir, so
# a rerun with hydra.run.dir=<the run dir> resumes after the last finished regime.
defaults:
  - config
  - _self_

n_agents: 1            # the single UGV of thesis 3.2.1 (6: the formation, ~6x the time)
t_stop: 5.0            # simulated time of every run (s); the damage integrates over it
chunk_size: 8          # controllers per chunk of a regime's worst-case study
minmax:
  gamma_factors: [1.2, 1.5, 2.0, 4.0, 10.0]  # the game at gamma = f x gamma_c (> 1), and plain NMPC
  starts: [tracking, regulation]   # tracking: the config's start and master_ref;
                                   # regulation: the reference at the start (nothing but w to reject)
  players: [unbounded, bounded]    # the game's w*: lam / (2 gamma) | clipped to the plant's box
  Tp: [0.1]                        # horizons (s); from 0.5 multiple shooting, ~6x the time
  damages: [tracking, final_error] # the worst-case study's damages (or min_distance, n_agents > 1)
  w_scales: [1.0, 3.0]             # the plant's bound w_bar x w_scale
  tuned: null          # a tuning.json of `tune.py worst_case=true` (its weights_final): a third controller
hydra:
  run:
    dir: outputs/minmax/${now:%Y-%m-%d_%H-%M-%S}
