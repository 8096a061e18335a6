# 13-D quadrotor (paper Sec. IV-B, spec 5.2): a rotor disc (arm 0.17 m) avoiding an infinite vertical cylinder
# (R = 0.5 m) on the z axis, T = 1 s. What differs from the defaults; top level: the reference run (about
# 3 h on an RTX 4090). There is no grid ground truth in 13 dimensions.
system: quadrotor
case:                     # how the case is run and shown (reachcli/run/case.py): not part of the config's digest
  plot: {x: px, y: py, slices: [all], rollouts: 16, obstacles: systems.quadrotor:cylinder}
  paper:
    compare: {vanilla: "71.26, 1.6 h", distillation: "42.99, 2.5 h", neural_cbf: "51.70 learned, 6.0 h",
              proposed: "93.69, 3.0 h"}
    ablation: "paper (quadrotor): full 93.69%, no finetuning 93.18%, no pretraining 93.87%, no time curriculum 0.00%"

mpc:
  num_states: 200000      # 20 batches of 10,000 (the reference's num_MPC_batches x MPC_batch_size)
  batch_size: 10000
  iterations: 20          # R: the reference's default for the quadrotor
  noise_std: [4.4721360, 2.8284271, 2.8284271, 2.0]  # the reference's eps_var [20, 8, 8, 4] used as variances
model:
  width: 512
  output_scale: 106.066   # value_var / 0.02 with value_var = sqrt(18) / 2
train:
  data_points: 5000       # the reference's (the paper's table: 10K)
  checkpoint_every: 1000
  log_every: 100
pretrain:
  steps: 1000             # the reference's (the paper's table: 20K)
curriculum:
  steps: 100000
finetune:
  steps: 3000             # epochs 101,000-104,000 of the reference (the paper's table: 10K)
  num_states: 10000
  batch_size: 1000
verify:
  slices:
    # the paper's Fig. 4 state (spec 5.2) with px, py free: plot it with --x px --y py
    fig4: {pz: 0.54, qw: 0.44, qx: -0.45, qy: 0.27, qz: -0.73, vx: -2.83, vy: -1.07, vz: -3.34,
           wx: 3.19, wy: -2.80, wz: 3.43}
    level-hover: {pz: 0.0, qw: 1.0, qx: 0.0, qy: 0.0, qz: 0.0, vx: 0.0, vy: 0.0, vz: 0.0,
                  wx: 0.0, wy: 0.0, wz: 0.0}

profiles:
  paper: {}
  cpu:                    # about 35 minutes on a 2-core CPU; benchmarks/LOG.md has how each value was chosen
    system_params:
      training_rate_range: [5.0, 5.0, 9.0]  # the closed loop leaves the +-5 box in wz: train where it goes
    mpc:
      num_states: 5000    # the paper's smallest D_MPC (its Table: 89.8% recovered)
      batch_size: 1000
      iterations: 10      # the Gaussian noise of N x H x m samples dominates gen-mpc on a CPU
    model:
      width: 128
      omega: 5.0          # the safe policy holds from more states than at omega 30
      drop_inputs: [pz, vz]  # the exact V ignores them (an infinite cylinder); they made deep violators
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
      num_states: 50000   # the deep violators that set delta are rare (about 2e-4 above V = 1)
      failure_fraction: 0.4  # keep the false positives found over relabels in every data batch
      relabel_every: 150
    verify:
      dt: 0.01
      integrator: rk4
  smoke:
    mpc: {num_states: 40, batch_size: 20, samples: 16, iterations: 3}
    model: {width: 32, hidden_layers: 2}
    train: {pde_points: 256, data_points: 64, checkpoint_every: 10, log_every: 5}
    pretrain: {steps: 20}
    curriculum: {steps: 40}
    finetune: {steps: 20, num_states: 40, batch_size: 20, dt: 0.02}
    verify: {epsilon: 0.05, beta: 1.0e-3, dt: 0.02, rounds: 3, volume_samples: 20000, candidate_batch: 5000,
             max_candidates: 200000, conformal_samples: 2000, conformal_levels: 20}
