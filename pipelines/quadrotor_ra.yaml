# The reference's reach-avoid quadrotor (systems/quadrotor_ra.py; spec 5.2, unused in the paper): the 13-D quadrotor
# reaches ||(px, py)|| < 0.3 m within T = 1 s without its rotor disc (arm 0.17 m) touching two infinite vertical
# cylinders (R = 0.5 m) with axes at (0, +-0.75). What differs from the defaults; top level: the reference's
# quadrotor run (the reference has no run of this variant, so the quadrotor's: about 3 h on an RTX 4090). There is
# no grid ground truth in 13 dimensions and the paper reports no number for it: verified volume only.
system: quadrotor_ra
case:                     # how the case is run and shown (reachcli/run/case.py): not part of the config's digest
  truth: none
  plot: {x: px, y: py, slices: [all], rollouts: 16, obstacles: systems.quadrotor_ra:cylinders}

mpc:
  num_states: 200000      # 20 batches of 10,000 (the reference's num_MPC_batches x MPC_batch_size)
  batch_size: 10000
  iterations: 20          # R: the reference's default for the quadrotor
  noise_std: [4.4721360, 2.8284271, 2.8284271, 2.0]  # the reference's eps_var [20, 8, 8, 4] used as variances
model:
  width: 512
  output_scale: 106.066   # value_var / 0.02 with value_var = sqrt(18) / 2 (the same class in either set_mode)
train:
  data_points: 5000
  checkpoint_every: 1000
  log_every: 100
pretrain:
  steps: 1000
curriculum:
  steps: 100000
finetune:
  steps: 3000             # epochs 101,000-104,000 of the reference
  num_states: 10000
  batch_size: 1000
verify:
  slices:
    # hover states with px, py free (the target between the cylinders): a level disc at rest, and yawed by 90 deg
    level-hover: {pz: 0.0, qw: 1.0, qx..wz: 0.0}
    yaw90-hover: {pz: 0.0, qw: 0.70710678, qx: 0.0, qy: 0.0, qz: 0.70710678, vx..wz: 0.0}

profiles:
  paper: {}
  cpu:                    # the quadrotor's cpu profile (benchmarks/LOG.md has how its values were chosen); not run yet
    system_params:
      training_rate_range: [5.0, 5.0, 9.0]  # the closed loop leaves the +-5 box in wz: train where it goes
    mpc:
      num_states: 5000
      batch_size: 1000
      iterations: 10
    model:
      width: 128
      omega: 5.0
      drop_inputs: [pz, vz]  # the exact V ignores them (the target and the cylinders are vertical and infinite)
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
      num_states: 50000
      failure_fraction: 0.4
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
