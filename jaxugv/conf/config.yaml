# One jaxugv study (SPEC §9). Any axis (scenario, gamma, seed, apf.radius, apf.intensity, Tp,
# u_max, formation_radius, topology_radius, w_scale, disturbance.period, disturbance.tau; see
# jaxugv/results/axes.py) given as a list is a vectorised axis of ONE compiled run (the study is their
# cross product); `-m key=a,b` runs separate hydra jobs instead.
defaults:
  - _self_
  - model: thesis      # the vehicle: thesis (SPEC §1) | unicycle (SPEC §10); conf/model/<name>.yaml

scenario: ideal        # ideal | nominal | robust
gamma: 10.0            # min-max game parameter (robust only), > 0
seed: 42               # disturbance draw (nominal, robust), SPEC §4
n_agents: 6            # 1 = the single UGV of thesis 3.2.1; 6 = master + pentagon
master_ref: null       # master reference, one entry per state; null = the model's default
                       # (thesis: [10, 0, pi/6]; 3.2.1 uses [20, 0, pi/6]; unicycle: [10, 5, 0, 0])
t_stop: 40.0           # simulated time (s), a multiple of Ts
Ts: 0.01               # sample time (s)
Tp: 0.1                # prediction horizon (s)
horizon_steps: 20      # RK4 steps over Tp in the prediction
u_max: 20.0            # control saturation |u_i| <= u_max
w_bar: [0.2, 0.2]      # plant disturbance w_i ~ U(-w_bar_i, w_bar_i)
w_scale: 1.0           # multiplies both components of w_bar (an axis: w_scale=[0.5,1,2])
disturbance:           # plant disturbance model (SPEC §12)
  kind: constant       # constant (thesis) | per_agent | piecewise | gauss_markov
  period: 1.0          # piecewise: seconds between draws
  tau: 1.0             # gauss_markov: time constant (s)
  shared: true         # piecewise / gauss_markov: one draw for every agent (false: per agent)
w_bound: null          # box on the predicted (worst-case) disturbance; null = unbounded
Q: null               # diagonal weights in state / control order; null = the model's defaults
R: null               # (thesis: Q = [10000, 500, 200], R = [15, 15], P = [30, 50, 50])
P: null
formation_radius: 3.0  # the formation's scale: polygon radius, spacing of the other shapes
start: model           # where the agents start: model (its initial_states, the thesis line) |
                       # slots (every follower on its slot around the master) | grid
start_spacing: 1.0     # start=grid: metres between grid neighbours (behind the master)
formation:
  shape: polygon       # polygon (thesis pentagon) | line | column | wedge | grid (jaxugv/formation/shapes.py)
apf:                   # artificial potential field (thesis 3.3, SPEC §6)
  radius: null         # influence radius r > 0
  intensity: null      # intensity m >= 0; null = APF off
  placement: prediction  # prediction (thesis) | plant | cost (repulsive potential in L)
topology: star         # which pairs the APF links: star (eq. 3.1) | radius (time-varying, 3.1)
topology_radius: 10.0  # link radius of the time-varying topology
safety_radius: 0.5     # distance counted as a near collision in close_samples
topology_max_neighbors: null  # k: each agent feels its k nearest linked agents, found by a cell
                       # list without an [N, N] matrix (large N); null = all pairs (the thesis)
topology_cell_capacity: 16  # agents per cell of that search (a fuller cell: neighbor_overflow)
solver:
  method: broyden      # broyden (Jacobians carried across samples) | newton (exact each step)
  max_iter: 20
  tol: 1.0e-10         # on max |lam(T) - 2P(s(T) - r)|
  rtol: 1.0e-12        # stop at tol + rtol max|lam| (relative to the costate); 0: absolute, SPEC
  warm_start: quadratic  # costate guess: quadratic | linear | previous (extrapolated solutions)
  line_search: 0       # > 0: safeguarded Broyden + Newton damped by up to this many halvings
  segments: auto       # multiple shooting (SPEC §11): M segments, horizon_steps a multiple of M;
                       # 1 = single shooting (the thesis); auto: 1 up to Tp = 0.1, then the fewest
                       # of <= 0.1 s (<= 0.025 s from Tp = 0.5, where u1 saturates) for the longest Tp
  continuation: null   # Tp-continuation stages of the first solve (null: 1 if M = 1, else 10)
  lanes_last: null     # residual batches on [nx, B] arrays (faster on the CPU, bit for bit the
                       # same; multiple shooting's segments and sweep too, to rounding): null
                       # wherever the model declares it, true required, false off
failure:               # when a scenario is declared diverged and frozen (SPEC §3)
  lam_max: 1.0e8       # a costate beyond this (the solve also stops there)
  state_max: 1.0e6     # a plant state beyond this
  patience: 10         # this many consecutive unconverged samples
worstcase:             # worst-case disturbance search (jaxugv/studies/worstcase.py, SPEC §13)
  damage: tracking     # tracking (Ts sum (s-r)'W(s-r), summed over agents) | final_error | min_distance
  state_weight: null   # W of the damage; null = the model's Q (thesis: [10000, 500, 200])
  intervals: 10        # K piecewise-constant intervals of w(t) over the run, |w_i| <= w_bar_i
  shared: true         # one profile for every agent (false: one per agent)
  restarts: 4          # random starting profiles per point (batched by vmap)
  iterations: 30       # projected Adam steps per restart
  learning_rate: 0.1   # Adam step in units of the bound w_bar (cosine decay to a tenth)
  init_from_mc: true   # restart 0 starts from the point's worst Monte-Carlo draw
  mc_samples: 64       # Monte-Carlo constant draws (seeds 0..n-1) scored for comparison
  seed: 0              # of the random restarts
  eval_batch: 32       # (point, disturbance) pairs per compiled evaluation call
plots: true            # trajectory / control PNGs (false: metrics-only mode, no T-sized arrays)
chunk_size: 256        # lanes per compiled call (null = the whole batch); bounds peak memory,
                       # and each finished chunk is stored (a rerun in the same run dir resumes)
progress: true         # chunks done, UGV-steps/s, ETA: hydra log, and a redrawn line on a TTY
resume: true           # reuse finished chunks of the same study in the run dir (false: discard)
max_plots: 12          # at most this many study points get figures
animate: false         # GIF of the formation in the plane for the first study points
max_animations: 4      # at most this many points get a GIF
record_every: 1        # figures: keep every k-th sample of the trajectories (metrics see all)
shard: 0               # job k of num_shards: this job runs the k-th block of the distinct lanes
num_shards: 1          # (1 = the whole study); merge: jaxugv-merge OUT 'DIR/*'
parquet: false         # also metrics.parquet: the rows of metrics.csv, typed (needs pyarrow:
                       # pip install "jaxugv[analysis]"); run.py and montecarlo.py
devices: null          # devices a chunk is sharded over (null = all; the CPU cores are devices,
                       # see jaxugv/runtime/host.py; JAXUGV_CPU_DEVICES=1 turns that off)
# persistent XLA compile cache (null = off); the environment variable JAXUGV_COMPILATION_CACHE
# moves it (a node-local disk on a cluster; the test suite's own session directory)
compilation_cache: ${oc.env:JAXUGV_COMPILATION_CACHE,'~/.cache/jaxugv/xla'}

hydra:
  job:
    chdir: false
