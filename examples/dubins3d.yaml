# The Dubins car avoiding a disc of radius 0.5 (examples/dubins3d.py): a user's own system and its pipeline.
# Only what differs from the defaults (reachcli/config.py); run from the project root:
#   make dubins3d        or   reach gen-mpc --config examples/dubins3d.yaml --profile cpu   (and the other stages)
system: examples.dubins3d:Dubins3D
case:                     # how it is run and shown: its plot (reachcli/run/case.py)
  plot: {x: x, y: y, slices: [all], rollouts: 12, obstacles: examples.dubins3d:obstacle_disc}

mpc:
  noise_std: [1.0]        # the reference's Dubins3D
ground_truth:
  # x, y, theta; every trajectory from the box stays within [-2, 2]^2 for T = 1 (speed 1), theta periodic
  grid: [121, 121, 48]
  domain: [[-2.0, 2.0], [-2.0, 2.0], [-3.1416, 3.1416]]
  dissipation: local
model:
  output_scale: 50.0
verify:
  slices:
    heading-0: {theta: 0.0}
    heading-pi/2: {theta: 1.5708}

profiles:
  paper: {}
  cpu:
    mpc:
      num_states: 3000
      batch_size: 1000
    model:
      width: 64           # about 3x faster steps and rollouts than 128 on one core
    train:
      pde_points: 3000    # with 6,000 curriculum steps as accurate as 5,000 x 4,000, and faster
      data_points: 1000
      lr: 5.0e-5
    pretrain:
      steps: 1000
    curriculum:
      steps: 6000
    finetune:
      steps: 2000         # the FP-weighted finetune lowers delta; 1,000 steps verify ~1-2 points less
      lr: 1.0e-5
    verify:
      dt: 0.02            # gives the same violators and delta as 0.01 at twice the speed
      integrator: rk4
  smoke:
    mpc: {num_states: 40, batch_size: 20, samples: 16, iterations: 3}
    ground_truth: {grid: [25, 25, 12], compile: false}
    model: {width: 32, hidden_layers: 2}
    train: {pde_points: 256, data_points: 64, checkpoint_every: 10, log_every: 5}
    pretrain: {steps: 20}
    curriculum: {steps: 40}
    finetune: {steps: 20, num_states: 40, batch_size: 20, dt: 0.02}
    verify: {epsilon: 0.05, beta: 1.0e-3, dt: 0.02, rounds: 3, volume_samples: 20000, candidate_batch: 5000,
             max_candidates: 200000, conformal_samples: 2000, conformal_levels: 20}
