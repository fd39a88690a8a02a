# Worst-case disturbance search (SPEC §13): python experiments/worstcase.py (jaxugv/studies/worstcase.py).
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
# worstcase.*: the attack's keys, defaults in config.yaml
hydra:
  run:
    dir: outputs/worstcase/${now:%Y-%m-%d_%H-%M-%S}
