# 13-D quadrotor (paper Sec. IV-B, spec 5.2): a rotor disc (arm 0.17 m) avoiding an infinite vertical
# cylinder (R = 0.5 m) on the z axis, T = 1 s. Top level: the reference run's values (spec 5.2, about
# 3 h on an RTX 4090); profiles override them. There is no grid ground truth in 13 dimensions.
system: quadrotor
system_params:
  collision_radius: 0.5
  arm: 0.17
  thrust_max: 20.0        # collective thrust in [-20, 20] (the reference lets it go negative)
  alpha_max: [8.0, 8.0, 4.0]
  horizon: 1.0
  failure: reference      # the reference's l(x), NaN-free; "exact": the true disc-to-cylinder distance
  training_rate_range: null  # body-rate half-widths [wx, wy, wz] of the training box (null: rate_range, 5)
  nominal: reference      # the reference's zero thrust (free fall); "hover": F = m g / C_T
seed: 0
device: cpu

mpc:
  num_states: 200000      # 20 batches of 10,000 (the reference's num_MPC_batches x MPC_batch_size)
  batch_size: 10000
  samples: 100            # N
  iterations: 20          # R (the reference's default for the quadrotor)
  dt: 0.02
  integrator: euler
  perturbation: gaussian
  update: best
  noise_std: [4.4721360, 2.8284271, 2.8284271, 2.0]  # the reference's eps_var [20, 8, 8, 4] used as variances
  time_margin: 0.1
  horizon_sampling: per_batch
  chunk_states: 1000

bootstrap:
  keep_initial: false
  box_margin: 0.01

model:
  width: 512
  hidden_layers: 3
  omega: 30.0
  output_scale: 106.066   # value_var / 0.02 with value_var = sqrt(18) / 2
  # states the network does not see; the reference feeds all 13 (the cpu profile drops pz and vz,
  # which the exact V ignores: an infinite cylinder, and nothing else reads them)
  drop_inputs: []

train:
  pde_points: 65000
  data_points: 5000       # the reference's num_MPC_data_samples (the paper's table: 10K)
  lr: 2.0e-5
  loss: l1
  time_margin: 0.1
  micro_batches: 1
  checkpoint_every: 1000
  log_every: 100

pretrain:
  steps: 1000             # the reference's (the paper's table: 20K)

curriculum:
  steps: 100000           # counter_end
  time_curriculum: true
  use_data: true
  refine: true
  refine_every: 0.2       # H_R
  lambda_init: 1.0
  lambda_cap: 1.0e5
  lambda_ema: 0.9
  lambda_every: 1
  importance: 1.0

finetune:
  steps: 3000             # epochs 101,000 - 104,000 of the reference (the paper's table: 10K)
  lr: 1.0e-6
  lr_decay: 0.9997
  lambda_fp: 100.0
  num_states: 10000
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
    # the paper's Fig. 4 state (spec 5.2) with px, py free: plot it with --x px --y py
    fig4: {pz: 0.54, qw: 0.44, qx: -0.45, qy: 0.27, qz: -0.73, vx: -2.83, vy: -1.07, vz: -3.34,
           wx: 3.19, wy: -2.80, wz: 3.43}
    level-hover: {pz: 0.0, qw: 1.0, qx: 0.0, qy: 0.0, qz: 0.0, vx: 0.0, vy: 0.0, vz: 0.0,
                  wx: 0.0, wy: 0.0, wz: 0.0}

profiles:
  paper: {}
  cpu:
    system_params:
      # train on yaw rates up to 9 (alpha_z 4 for T = 1 s from the box edge), verify on the reference's
      # +-5: the closed loop leaves the box in wz and was queried where the network never trained
      training_rate_range: [5.0, 5.0, 9.0]
    mpc:
      num_states: 5000    # the paper's smallest |D_MPC| (its Table: 89.8% recovered)
      batch_size: 1000
      iterations: 10      # R: the Gaussian noise of N x H x m samples is most of gen-mpc's time on a CPU
    model:
      width: 128
      omega: 5.0          # benchmarks/quadrotor_policy_check.py: the safe policy holds from 94.3% (omega 30: 83.5%)
      # the exact V ignores pz and vz; with them the deep violators left the box in pz/vz first
      # (benchmarks/violators.py). Without them, seed 0: verified 14.3% -> 24.3%, round-1 violators
      # 4,580 -> 3,706; seed 1: still empty (rare failures at V 2.4-3.3; benchmarks/RESULTS.md)
      drop_inputs: [pz, vz]
    train:
      pde_points: 8000
      data_points: 2000
      lr: 5.0e-5
    pretrain:
      steps: 2000
    curriculum:
      steps: 15000
    finetune:
      steps: 1500
      lr: 1.0e-5
      # the deep violators that set delta are rare (2e-4 at V > 1: fast approaches where V is optimistic);
      # 2,000 starts once never saw them. 50,000 starts, new labels every 300 steps: verified 24.3% / 0% ->
      # 46.4% / 45.5% (seeds 0 / 1; benchmarks/RESULTS.md, "Fifth quality runs")
      num_states: 50000
      # those failures were still 0.1-0.2% of the labels: the labels the network calls safe that its
      # rollouts call unsafe are kept over relabels and make 40% of every data batch; new labels every
      # 150 steps. Verified 46.4% / 45.5% -> 78.1% / 81.3% (benchmarks/RESULTS.md, "Sixth quality runs")
      failure_fraction: 0.4
      relabel_every: 150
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
