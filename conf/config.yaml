# One jaxugv study (SPEC §9). Any of scenario, gamma, seed, apf.radius, apf.intensity given as a
# list is a vectorised axis of ONE compiled run (the study is their cross product);
# `-m key=a,b` runs separate hydra jobs instead.
scenario: ideal        # ideal | nominal | robust
gamma: 10.0            # min-max game parameter (robust only), > 0
seed: 42               # disturbance draw (nominal, robust), SPEC §4
n_agents: 6            # 1 = the single UGV of thesis 3.2.1; 6 = master + pentagon
master_ref: [10.0, 0.0, 0.5235987755982988]   # master (x, v, theta); thesis 3.2.1 uses [20, 0, pi/6]
t_stop: 40.0           # simulated time (s), a multiple of Ts
Ts: 0.01               # sample time (s)
Tp: 0.1                # prediction horizon (s)
horizon_steps: 20      # RK4 steps over Tp in the prediction
u_max: 20.0            # control saturation |u_i| <= u_max
w_bar: [0.2, 0.2]      # plant disturbance w_i ~ U(-w_bar_i, w_bar_i)
w_bound: null          # box on the predicted (worst-case) disturbance; null = unbounded
Q: [10000.0, 500.0, 200.0]
R: [15.0, 15.0]
P: [30.0, 50.0, 50.0]
formation_radius: 3.0  # pentagon radius around the master
apf:                   # artificial potential field (thesis 3.3, SPEC §6)
  radius: null         # influence radius r > 0
  intensity: null      # intensity m >= 0; null = APF off
  placement: prediction  # prediction (thesis) | plant | cost (repulsive potential in L)
topology: star         # which pairs the APF links: star (eq. 3.1) | radius (time-varying, 3.1)
topology_radius: 10.0  # link radius of the time-varying topology
safety_radius: 0.5     # distance counted as a near collision in close_samples
solver:
  method: broyden      # broyden (carried inverse Jacobian) | newton (exact Jacobian each step)
  max_iter: 20
  tol: 1.0e-10         # on max |lam(T) - 2P(s(T) - r)|
  warm_start: quadratic  # costate guess: quadratic | linear | previous (extrapolated solutions)
  line_search: 0       # > 0: safeguarded Broyden + Newton damped by up to this many halvings
plots: true            # trajectory / control PNGs (false: metrics-only mode, no T-sized arrays)
chunk_size: 256        # lanes per compiled call (null = the whole batch); bounds peak memory,
                       # and each finished chunk is stored (a rerun in the same run dir resumes)
progress: true         # chunks done, UGV-steps/s, ETA: hydra log, and a redrawn line on a TTY
resume: true           # reuse finished chunks of the same study in the run dir (false: discard)
max_plots: 12          # at most this many study points get figures
record_every: 1        # figures: keep every k-th sample of the trajectories (metrics see all)
devices: null          # devices a chunk is sharded over (null = all; the CPU cores are devices,
                       # see experiments/runtime.py; JAXUGV_CPU_DEVICES=1 turns that off)
compilation_cache: ~/.cache/jaxugv/xla  # persistent XLA compile cache (null = off)

hydra:
  job:
    chdir: false
