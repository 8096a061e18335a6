# 40-D publisher-subscriber system (paper Sec. IV-E, spec 5.4: the reference code's constants, which
# produced the paper's numbers). A reach problem: V <= 0 where every subscriber can be driven into the
# target. Exact ground truth by decomposition into 2-D (publisher, subscriber) pairs. The paper's
# printed form is system_params {mu: 20, alpha: 1, gamma: 0, u_max: 1, r: 0.7071, target: max}.
system: pubsub
system_params:
  n: 40
  self_damping: -0.5
  coupling: -1.0
  input_gain: 0.4
  gamma: 20.0
  beta: 0.0
  mu: 0.0
  alpha: 0.0
  u_max: 0.5
  r: 0.25
  target: sum
  horizon: 1.0
seed: 0
device: cpu

mpc:
  num_states: 60000       # 12 batches of 5,000 (the reference's run)
  batch_size: 5000
  samples: 100
  iterations: 20
  dt: 0.034               # the reference's MPC_dt for this system
  integrator: euler
  perturbation: gaussian
  update: best
  noise_std: [0.7071068]  # the reference's eps_var = 0.5 used as a variance (above u_max: heavy clipping)
  time_margin: 0.1
  horizon_sampling: per_batch
  chunk_states: 1000

bootstrap:
  keep_initial: false
  box_margin: 0.01

ground_truth:
  # W(tau, x0, xi) of one pair on [-1, 1]^2: the box is invariant under every control (dx_i < 0 at
  # x_i = 1, dx0 = -x0 / 2), so the grid needs no margin. 101^2 agrees with 201^2 to 2.9e-3 at most.
  method: decomposition
  grid: [101, 101]
  domain: [[-1.0, 1.0], [-1.0, 1.0]]
  scheme: weno5
  dissipation: local
  integrator: tvd_rk3
  cfl: 0.75
  save_every: 0.01        # the min over tau uses W's linear interpolation between these slices
  dtype: float32
  store: full
  compile: false

model:
  width: 512
  hidden_layers: 3
  omega: 30.0
  output_scale: 25.0      # value_var / 0.02 with value_var = 0.5

train:
  pde_points: 15000
  data_points: 1000
  lr: 1.0e-5
  loss: l1
  time_margin: 0.1
  micro_batches: 1
  checkpoint_every: 1000
  log_every: 100

pretrain:
  steps: 1000

curriculum:
  steps: 100000
  time_curriculum: true
  use_data: true
  refine: true
  refine_every: 0.2
  lambda_init: 1.0
  lambda_cap: 1.0e5
  lambda_ema: 0.9
  lambda_every: 1
  importance: 1.0

finetune:
  steps: 19000            # epochs 101,000 - 120,000 of the reference
  lr: 1.0e-6
  lr_decay: 0.9997
  lambda_fp: 100.0
  num_states: 5000
  batch_size: 1000
  dt: 0.005
  keep_fraction: 0.6667
  relabel_every: 20000

verify:
  method: scenario
  epsilon: 1.0e-3
  beta: 1.0e-16
  rounds: 5
  dt: 0.0025
  integrator: euler
  recheck: true
  volume_samples: 1000000
  candidate_batch: 100000
  max_candidates: 10000000
  conformal_samples: 300000
  conformal_levels: 100
  chunk: 100000
  slices:
    symmetric: {"x2..x39": x1}     # the plane of the reference's vgt_40D: x1 = ... = x39
    others-zero: {"x2..x39": 0.0}  # the (x0, x1) plane with the other subscribers at 0
    others-half: {"x2..x39": 0.5}

profiles:
  paper: {}
  cpu:
    mpc:
      num_states: 2000    # ~30 labels each after bootstrap (a reach trajectory's minimum comes late)
      batch_size: 1000
      iterations: 10      # R: 39 x 100 x 30 Gaussian draws per state and iteration dominate on a CPU
    model:
      width: 128
      # omega stays the reference's 30: at omega 10 the MSE halved (0.021, 0.013) but the verified set
      # fell to 73% and 27% of the true one (omega 30: 85% and 88.5%, MSE 0.041 and 0.004); benchmarks/RESULTS.md
    train:
      pde_points: 8000
      data_points: 2000
      lr: 5.0e-5
    pretrain:
      steps: 2000
    curriculum:
      steps: 12000
      # kappa (curriculum.importance) stays 1: at 5 the boundary error grew (rms 0.119, 0.1% tail -0.40) and
      # the verified set fell to delta -0.53, 32% of the true set, MSE 0.070 (seed 0; benchmarks/RESULTS.md)
    finetune:
      # 32,000 steps at 2,000 collocation points (the curriculum's 8,000 cost twice the time per step), from 2e-5
      # down to 3.7e-7, new labels every 6,400: verified 89.6% / 90.4% of the true set, MSE 0.0014 / 0.0007
      # (seeds 0 / 1, one thread; alone, `make pubsub [SEED=1]`: 91.3% / 91.6%, MSE 0.0009 / 0.0008, 31-41 min).
      # 10,000 steps at 8,000 points in the same time: 88.9% / 89.2%, MSE 0.0081 / 0.0013. What is
      # left sits on the exact V's ridge at x0 near 0. lr 3e-5 went unstable on seed 0 (benchmarks/RESULTS.md,
      # "Eighth quality runs", "Ninth quality runs")
      steps: 32000
      pde_points: 2000
      lr: 2.0e-5
      lr_decay: 0.999875
      relabel_every: 6400
      num_states: 2000
      # failure_fraction stays 0: at 0.4 (20,000 starts, new labels every 150 steps) seed 0's first pool
      # was 400 labels and the value rose everywhere (verified set empty); at 0.1, 85.7% / 88.1% of the
      # true set against 84.7% / 88.5% (benchmarks/RESULTS.md, "Seventh quality runs")
    verify:
      dt: 0.01
      integrator: rk4
  smoke:                  # the full 40 dimensions, tiny everything else
    mpc:
      num_states: 40
      batch_size: 20
      samples: 16
      iterations: 3
    ground_truth:
      grid: [41, 41]
      save_every: 0.05
    model:
      width: 32
      hidden_layers: 2
    train:
      pde_points: 256
      data_points: 64
      checkpoint_every: 10
      log_every: 5
    pretrain:
      steps: 20
    curriculum:
      steps: 40
    finetune:
      steps: 20
      num_states: 40
      batch_size: 20
      dt: 0.02
    verify:
      epsilon: 0.05
      beta: 1.0e-3
      dt: 0.02
      rounds: 3
      volume_samples: 20000
      candidate_batch: 5000
      max_candidates: 200000
      conformal_samples: 2000
      conformal_levels: 20
