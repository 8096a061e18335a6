# Parameterized vertical drone (paper Sec. IV-A): state (z, vz, K), avoid ground and ceiling, T = 1.2 s.
# Top level: the reference run's values; profiles override them.
system: drone2d
system_params:
  k_max: 12.0
  gravity: 9.8
  horizon: 1.2
  nominal: reference      # the reference's hover thrust g / k_max for every K ("hover": g / K)
seed: 0
device: cpu

mpc:
  num_states: 300         # |D_MPC| (paper: 300 initial states, ~10K labels after bootstrap)
  batch_size: 100
  samples: 100            # N
  iterations: 10          # R (the reference passes 10 for the drones)
  dt: 0.02
  integrator: euler       # the paper's; rk4 removes Euler's O(dt) bias (0.12 m over a 1.2 s free fall)
  perturbation: gaussian
  update: best
  noise_std: [1.4142136]  # the reference's eps_var = 2 used as a variance
  time_margin: 0.1
  horizon_sampling: per_batch
  chunk_states: 1000

bootstrap:
  keep_initial: false
  box_margin: 0.01

ground_truth:
  # z, vz, K. The domain holds every trajectory that starts in the box within T = 1.2 s (z from
  # -12.4 to 9.9, |vz| up to 15.8), so no value inside the box leans on the grid's edge; K slices
  # are independent (dK = 0), so K's spacing only matters for interpolation.
  grid: [471, 341, 25]    # dz = 0.05, dvz = 0.1, dK = 0.5
  domain: [[-13.0, 10.5], [-17.0, 17.0], [0.0, 12.0]]
  scheme: weno5
  dissipation: local
  integrator: tvd_rk3
  cfl: 0.75
  save_every: 0.1
  dtype: float32
  store: box
  compile: true

model:
  width: 128              # the drones use 128 (the paper's table: 512 for the others)
  hidden_layers: 3
  omega: 30.0
  output_scale: 50.0      # value_var / 0.02 with value_var = 1

train:
  pde_points: 65000       # N_PDE (paper's table)
  data_points: 10000      # N_MPC
  lr: 2.0e-5
  loss: l1
  time_margin: 0.1
  micro_batches: 1
  checkpoint_every: 500
  log_every: 50

pretrain:
  steps: 20000

curriculum:
  steps: 40000            # N_c
  time_curriculum: true
  use_data: true
  refine: true
  refine_every: 0.24      # H_R (the reference's value for the drones; the paper's text says 0.2)
  lambda_init: 1.0
  lambda_cap: 1.0e5
  lambda_ema: 0.9
  lambda_every: 1
  importance: 1.0

finetune:
  steps: 10000
  lr: 1.0e-6
  lr_decay: 0.9997
  lambda_fp: 100.0
  num_states: 1000
  batch_size: 100
  dt: 0.005
  keep_fraction: 0.6667
  relabel_every: 20000

verify:
  method: scenario
  epsilon: 1.0e-3
  beta: 1.0e-16
  rounds: 5               # M
  dt: 0.0025              # the reference's rollout step
  integrator: euler
  recheck: true
  volume_samples: 1000000
  candidate_batch: 100000
  max_candidates: 10000000
  conformal_samples: 300000
  conformal_levels: 100
  chunk: 100000
  slices:
    K=12: {K: 12.0}

profiles:
  paper:
    ground_truth:
      grid: [941, 681, 49]  # dz = 0.025, dvz = 0.05, dK = 0.25 (a GPU's size)
  cpu:
    mpc:
      num_states: 5000    # the reference's drone run: 5 batches of 1000 (MPC is cheap next to training)
      batch_size: 1000
      iterations: 20      # less suboptimal labels: their bias pulls V (and the safe set) down
      integrator: rk4     # labels without Euler's bias: the MSE is measured against continuous time
    train:
      pde_points: 8000
      data_points: 2000
      lr: 5.0e-5
    pretrain:
      steps: 2700
    curriculum:
      steps: 5400
    finetune:
      steps: 1350
      lr: 1.0e-5          # 1,350 steps instead of 10K: at 1e-6 the unbiased policy labels barely move V
    verify:
      dt: 0.01
      integrator: rk4
  smoke:
    mpc:
      num_states: 40
      batch_size: 20
      samples: 16
      iterations: 3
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
      dt: 0.01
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
    ground_truth:
      grid: [48, 35, 3]
      compile: false
