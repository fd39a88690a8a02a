# Monte Carlo of the thesis grid over disturbance seeds: python experiments/montecarlo.py
# Shared settings come from config.yaml. Metrics-only (plots is forced false), chunked through the
# results store: rerun with hydra.run.dir=<the run dir> to resume an interrupted run.
defaults:
  - config
  - _self_

seeds: 100             # seeds seed_start..seed_start+seeds-1 (thesis_disturbance(seed, w_bar))
seed_start: 0          # the first seed of seeds=n (seed_list: explicit seeds instead)
seed_list: null        # explicit seeds, e.g. [1, 7, 42]
scenario: [ideal, nominal, robust]
gamma: [2.0, 4.0, 10.0, 25.0]
apf:
  radius: [1.0, 2.0, 3.5]
  intensity: [5.0, 10.0, 17.5, 25.0]
n_agents: 6
chunk_size: 128        # lanes per compiled call and per stored chunk
n_boot: 2000           # bootstrap resamples of the CI of the mean
boot_seed: 0           # numpy seed of the bootstrap (reproducible statistics)
confidence: 0.95       # level of the bootstrap CI
mc_plots: true         # distributions and failure rate against gamma (PNG)

hydra:
  run:
    dir: outputs/montecarlo/${now:%Y-%m-%d_%H-%M-%S}
