# The horizon study (python experiments/horizon.py; issue 10 item 4, SPEC §8, §10, §11).
# Shared settings (weights, Ts, u_max, w_bar, solver.*, seed) come from config.yaml; the study
# sets its own Tp, horizon_steps, segments, n_agents, master_ref, t_stop and w_bound per part.
defaults:
  - config
  - _self_

seed: 42                 # the disturbance draw of every disturbed lane (SPEC §4)
progress: false          # the calls are short: no redrawn progress line
horizon:
  Tp: [0.1, 0.2, 0.3, 0.5, 1.0]   # horizons (s); 2.0 alone takes ~8 min more
  rk4_step: 0.005        # prediction RK4 step (s): horizon_steps = Tp / rk4_step
  segment_max: 0.1       # longest multiple-shooting segment (s): segments = ceil(Tp / this)
  workers: 2             # threads running the compiled calls (1: one after the other); one
                         # traces and compiles the next call while another runs
  formation:             # (b), (c), parts 2 and 3: the thesis formation from its initial states
    t_stop: 10.0         # s (the theta offsets settle by ~10 s at Tp = 0.1; the thesis' 40 s)
    master_ref: [10.0, 0.0, 0.5235987755982988]
    gammas: [4.0, 6.0, 8.0, 10.0, 15.0, 25.0, 40.0]   # first batch, both players
    w_bound: [0.2, 0.2]  # the bounded disturbance player's box (SPEC §3, §11)
    chunk_size: 4        # lanes per compiled call; the refining batch fills one chunk
    share_problem: false # true: one compiled Problem for all Tp (the longest Tp's steps)
  single:                # (a): one UGV from a start that does not saturate the control
    Tp: null             # null: horizon.Tp; []: part off
    t_stop: 6.0
    s0: [5.0, 0.0, 0.0]
    master_ref: [5.5, 0.0, 0.5235987755982988]
    gamma_factors: [0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0, 3.0]  # x the linearised critical gamma
    chunk_size: 8
    share_problem: false
  unicycle:              # part 4: pose stabilisation of one unicycle (SPEC §10), ideal scenario
    t_stop: 10.0         # the lateral residual settles within ~6 s
    Tp: null             # null: horizon.Tp; []: part off
    chunk_size: 8
    share_problem: true  # one compiled Problem (the longest Tp's 5 ms steps; finer for shorter)
