# Tuning the NMPC weights by gradient: python experiments/tune.py (jaxugv/studies/tune.py).
# Shared settings (model, solver, Q/R/P start values = thesis weights) come from config.yaml;
# `seed` is unused (training seeds 0..train_seeds-1, held-out seeds 1000..1000+heldout_seeds-1).
defaults:
  - config
  - _self_

scenario: robust       # nominal | robust (ideal has no disturbance to tune for)
gamma: 10.0            # robust only; tuned as 1/gamma when `tune` lists gamma
t_stop: 10.0           # simulated time of every training / held-out run (s)
iterations: 30         # Adam steps
train_seeds: 8         # seeds 0..train_seeds-1 (thesis_disturbance), the training batch
heldout_seeds: 8       # seeds 1000..1000+heldout_seeds-1, evaluated, never trained on
heldout_every: 5       # held-out objective every this many iterations (and at start and end)
learning_rate: 0.05    # Adam on the log-weights (log Q, log R, log P; 1/gamma and m linear)
backtrack: true        # a step whose weights make a training lane diverge is rejected, lr halved
tune: [Q, R, P]        # among Q, R, P, gamma, apf_intensity; the others stay fixed
objective:             # J = tracking + consumption + safety (jaxugv.analysis.gradients.Objective)
  state_weight: [10000.0, 500.0, 200.0]   # W of the tracking cost, fixed (thesis Q)
  consumption_weight: 1.0                 # c: weight on Ts sum |u1|
  safety_weight: 100.0                    # b: weight on Ts sum relu(safety_radius - d_ij)^2
  safety_radius: 0.5
grad_check: true       # finite-difference check of the gradient once at the start
grad_check_seeds: 2    # ... on seeds 0..grad_check_seeds-1
grad_check_t_stop: 0.5 # ... over this simulated time
plots: true            # objective_history.png, closed_loop.png
worst_case: false      # true: min over the weights of the worst-case damage found by the attack
                       # (jaxugv/studies/robust_tuning.py; the worstcase.* keys of config.yaml:
                       # its iterations are the attack steps per outer iteration)
solver:                # tuned weights saturate often: the safeguarded, damped solver (pmp.py)
  line_search: 4

hydra:
  run:
    dir: outputs/tune/${now:%Y-%m-%d_%H-%M-%S}
