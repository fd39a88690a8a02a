# The main job: every study of thesis chapter 3 (python experiments/thesis.py).
# Shared settings (weights, Ts, Tp, horizon_steps, seed, u_max, ...) come from config.yaml.
defaults:
  - config
  - _self_

n_agents: 6
seed: 42
apf:
  placement: prediction   # the thesis' placement (x push in the BVP model)
thesis:
  single_ref: [20.0, 0.0, 0.5235987755982988]     # 3.2.1, single UGV and formation
  robust_ref: [10.0, 0.0, 0.5235987755982988]     # re-formation target, 3.2.2 and 3.3
  gammas: [2.0, 4.0, 10.0, 25.0]                  # 3.2.2
  apf_gammas: [4.0, 10.0]                         # 3.3: the thesis' 4 (below critical) and 10
  apf_radii: [1.0, 2.0, 3.5]
  apf_intensities: [5.0, 10.0, 17.5, 25.0]
  critical_scan: [5.0, 6.0, 7.0, 7.5, 8.0, 9.0]   # extra gammas of the closed-loop bracket
  critical_refine: 8                              # gammas of the refining batch
  reform_tol: 0.02                                # re-formation starts once all errors < this
