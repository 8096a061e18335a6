# DeepReach's Air3D (systems/air3d.py): an evader (control u, |u| <= 3) avoids a pursuer (disturbance d, |d| <= 3),
# both at 0.75 m/s, in the evader's frame; state (x, y, psi), avoid ||(x, y)|| <= 0.25 over T = 1 s.
# What differs from the defaults (reachcli/config.py). The MPC labels play the worst of mpc.disturbance_samples
# sampled disturbances (refinement: the learned d*), verify every rollout against the learned d* and
# verify.disturbance_samples sampled ones; the safety filter's episodes play filter.opponent (issue 33).
system: air3d
case:                     # how it is run and shown (reachcli/run/case.py)
  plot: {x: x, y: y, slices: [all], obstacles: systems.air3d:capture_disc}
  filter: {nominal: systems.air3d:straight_ahead}  # for `reach filter`; the pipeline does not run it

ground_truth:
  # x, y, psi. The turn terms (u y, -u x) rotate (x, y) without changing its norm, so d||(x, y)||/dt is the
  # radial part of (v cos psi - v, v sin psi), at most |(v cos psi - v, v sin psi)| <= 2 v = 1.5: from the box
  # (||(x, y)|| <= sqrt(2)) every trajectory stays within ||(x, y)|| <= 1.415 + 1.5 = 2.92 over T = 1, so each
  # of x and y within [-2.92, 2.92], inside the domain; psi periodic
  grid: [121, 121, 48]    # dx = dy = 0.05, dpsi = 7.5 degrees
  domain: [[-3.0, 3.0], [-3.0, 3.0], [-3.1416, 3.1416]]
  dissipation: local      # |dx| <= 1.5 + 3 |y| grows across the domain: a global alpha would blur the box
verify:
  slices:
    psi-0: {psi: 0.0}
    psi-pi/2: {psi: 1.5708}

profiles:
  paper:
    ground_truth:
      grid: [241, 241, 96]  # dx = dy = 0.025 (a GPU's size)
  cpu:                      # a 2-core CPU, the whole chain (issue 33's target: 15 min; benchmarks/LOG.md, "Air3D's faster profile")
    ground_truth:
      grid: [121, 121, 48]
    mpc:
      num_states: 1000
      batch_size: 1000
      iterations: 10
      integrator: rk4
      refine_opponent: sampled  # the learned d* costs a network gradient per sample and step: 14+ min a refinement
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
      refine_every: 0.5
    finetune:
      steps: 1000
      lr: 1.0e-5
      num_states: 1000
    verify:
      dt: 0.02
      integrator: rk4
  smoke:                    # seconds: for tests
    mpc: {num_states: 40, batch_size: 20, samples: 16, iterations: 3}
    ground_truth: {grid: [25, 25, 12], compile: false}
    model: {width: 32, hidden_layers: 2}
    train: {pde_points: 256, data_points: 64, checkpoint_every: 10, log_every: 5}
    pretrain: {steps: 20}
    curriculum: {steps: 40}
    finetune: {steps: 20, num_states: 40, batch_size: 20, dt: 0.02}
    verify: {epsilon: 0.05, beta: 1.0e-3, dt: 0.02, rounds: 3, volume_samples: 20000, candidate_batch: 5000,
             max_candidates: 200000, conformal_samples: 2000, conformal_levels: 20}
