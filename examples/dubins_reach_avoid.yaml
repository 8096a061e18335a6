# A Dubins car (speed 1, |u| <= 1.2) that must reach the disc of radius 0.25 at (0.6, 0) within T = 1.5 s without
# touching the disc of radius 0.2 at the origin (examples/dubins_reach_avoid.py): a user's own reach-avoid system.
# Only what differs from the defaults (reachcli/config.py); run from the project root:
#   reach ground-truth --config examples/dubins_reach_avoid.yaml --profile cpu
# Every learning stage counts the reach-avoid path cost (labels, the brat residual, verify); the safety filter
# refuses it in one line: it keeps a system out of a failure set, and a liveness filter is not built (issue 33).
system: examples.dubins_reach_avoid:DubinsReachAvoid
case:                     # how it is run and shown (reachcli/run/case.py)
  plot: {x: x, y: y, slices: [all], obstacles: examples.dubins_reach_avoid:obstacle_disc}

ground_truth:
  # x, y, theta; at speed 1 every trajectory from the box stays within [-2.5, 2.5]^2 for T = 1.5, theta periodic
  grid: [126, 126, 48]    # dx = dy = 0.04
  domain: [[-2.5, 2.5], [-2.5, 2.5], [-3.1416, 3.1416]]
  dissipation: local
verify:
  slices:
    heading-0: {theta: 0.0}
    heading-pi: {theta: 3.1416}

profiles:
  paper:
    ground_truth:
      grid: [251, 251, 96]
  cpu:                      # a 2-core CPU, the whole chain (issue 33's target: 15 min); dubins3d's cpu profile
    ground_truth:
      grid: [126, 126, 48]
    mpc:
      num_states: 3000
      batch_size: 1000
    model:
      width: 64
    train:
      pde_points: 3000
      data_points: 1000
      lr: 5.0e-5
    pretrain:
      steps: 1000
    curriculum:
      steps: 6000
    finetune:             # the FP-weighted finetune on failures and the boundary: 51.7% -> 74.3% of the true set
      steps: 6000         # (benchmarks/LOG.md, "dubins_reach_avoid")
      lr: 3.0e-5
      failure_fraction: 0.5
      boundary_fraction: 0.5
    verify:
      dt: 0.02
      integrator: rk4
  smoke:
    mpc: {num_states: 40, batch_size: 20, samples: 16, iterations: 3}
    ground_truth: {grid: [26, 26, 12], compile: false}
    model: {width: 32, hidden_layers: 2}
    train: {pde_points: 256, data_points: 64, checkpoint_every: 10, log_every: 5}
    pretrain: {steps: 20}
    curriculum: {steps: 40}
    finetune: {steps: 20, num_states: 40, batch_size: 20, dt: 0.02}
    verify: {epsilon: 0.05, beta: 1.0e-3, dt: 0.02, rounds: 3, volume_samples: 20000, candidate_batch: 5000,
             max_candidates: 200000, conformal_samples: 2000, conformal_levels: 20}
