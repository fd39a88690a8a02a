# Falsification by the ARCH-COMP protocol (issue 24): python experiments/falsify.py
# (jaxugv/studies/falsify.py). The controllers are the study points (the axes of run.py); shared
# settings (model, formation, solver, weights) come from config.yaml. Each (requirement,
# controller, method) cell is stored as it finishes: rerun with hydra.run.dir=<the run dir> to resume.
defaults:
  - config
  - _self_

scenario: [nominal, robust]
gamma: 10.0
n_agents: 6            # the thesis formation from its start line (the closest approach, 0.08 m, at 0.07 s)
t_stop: 3.0            # simulated time of every run (s)
plots: true            # falsification.png
falsify:
  trials: 10           # independent trials per (requirement, controller, method)
  budget: 1500         # simulations per trial (a gradient counts as gradient_cost of them)
  methods: [gradient, random, cma, annealing]  # cma needs pip install "jaxugv[falsify]"
  requirements: [safety, settling, heading]
  thresholds:          # a number or a list per requirement (each a requirement instance). Of
                       # each pair one is hard for the nominal controller, one for the robust:
                       # per-agent profiles, nominal / robust, the best of random search's 400
                       # simulations: min distance 0.0037 / 0.050 m, position error 4.13 / 3.87 m,
                       # heading error 0.192 / 0.161 rad; of the gradient's 300: 0.0017 / 0.047,
                       # 4.36 / 3.99, 0.218 / 0.176
    safety: [0.003, 0.048]  # d_safe (m): min_t min_{i != j} |p_i - p_j| - d_safe
    settling: [3.95, 4.3]   # eps (m): eps - max_{t >= T_s} max_i |p_i - slot_i|
    heading: [0.17, 0.21]   # theta_max (rad): theta_max - max_{t >= T_s} max_i |theta_i - theta_ref_i|
  settle_time: 2.0     # T_s of settling and heading (s)
  intervals: 10        # K piecewise-constant intervals of w over the run, |w_i| <= w_bar_i
  shared: false        # one profile per agent (true: one shared by every agent)
  seed: 0              # trial t of every method draws from default_rng([seed, t])
  gradient_cost: auto  # simulations a gradient counts as: auto (measured once per run) or a number
  eval_batch: 64       # rows per compiled evaluation call at most
  restarts: 1          # gradient: profiles descended together
  learning_rate: 1.0   # gradient: Adam step in units of the bound (cosine decay to a tenth);
                       # 1: the first step goes to the box's faces (the worst cases are bang-bang)
  tau:                 # gradient: smoothing of each requirement's min / max, in its units
    safety: 0.002      # (m: a logsumexp over pairs and samples within a few mm of the closest)
    settling: 0.0      # 0: the exact sub-gradient (the extreme sample and agent)
    heading: 0.0
  patience: 15         # gradient: steps without a new best before a restart starts afresh (0: never)
  random_batch: 50     # random: profiles drawn a round
  cma_sigma: 0.5       # cma: initial step size in units of the bound
hydra:
  run:
    dir: outputs/falsify/${now:%Y-%m-%d_%H-%M-%S}
