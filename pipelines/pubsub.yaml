# 40-D publisher-subscriber system (paper Sec. IV-E, spec 5.4: the reference code's constants, which produced the
# paper's numbers). A reach problem: V <= 0 where every subscriber can be driven into the target; exact ground
# truth by decomposition into 2-D (publisher, subscriber) pairs. The paper's printed form is
# system_params {mu: 20, alpha: 1, gamma: 0, u_max: 1, r: 0.7071, target: max}. What differs from the defaults.
system: pubsub
case:                     # how the case is run and shown (reachcli/run/case.py): not part of the config's digest
  plot: {x: x0, y: x1, slices: [all]}
  paper:
    compare: {vanilla: "38.21 of the true set (MSE 11.27), 1.3 h", proposed: "97.14 (MSE 0.0062), 2.8 h"}

mpc:
  num_states: 60000       # 12 batches of 5,000 (the reference's run)
  batch_size: 5000
  iterations: 20
  dt: 0.034               # the reference's MPC_dt for this system (horizons are ceil(T_b / dt) steps)
  noise_std: [0.7071068]  # the reference's eps_var = 0.5 used as a variance (above u_max: heavy clipping)
ground_truth:
  # W(tau, x0, xi) of one pair on [-1, 1]^2: the box is invariant under every control, so the grid needs no
  # margin; 101^2 agrees with 201^2 to 2.9e-3 at most
  method: decomposition
  grid: [101, 101]
  domain: [[-1.0, 1.0], [-1.0, 1.0]]
  dissipation: local
  save_every: 0.01        # the min over tau interpolates W linearly between these slices
  store: full
  compile: false
model:
  width: 512
  output_scale: 25.0      # value_var / 0.02 with value_var = 0.5
train:
  pde_points: 15000
  data_points: 1000
  lr: 1.0e-5
  checkpoint_every: 1000
  log_every: 100
pretrain:
  steps: 1000
curriculum:
  steps: 100000
finetune:
  steps: 19000            # epochs 101,000-120,000 of the reference
  num_states: 5000
  batch_size: 1000
verify:
  slices:
    symmetric: {"x2..x39": x1}     # the plane of the reference's vgt_40D: x1 = ... = x39
    others-zero: {"x2..x39": 0.0}  # the (x0, x1) plane with the other subscribers at 0
    others-half: {"x2..x39": 0.5}

profiles:
  paper: {}
  cpu:                    # 31-41 minutes on a 2-core CPU; benchmarks/LOG.md has how each value was chosen
    mpc:
      num_states: 2000
      batch_size: 1000
      iterations: 10      # 39 x 100 x 30 Gaussian draws per state and iteration dominate on a CPU
    model:
      width: 128          # omega stays 30: at 10 the MSE halved but the verified set shrank
    train:
      pde_points: 8000
      data_points: 2000
      lr: 5.0e-5
    pretrain:
      steps: 2000
    curriculum:
      steps: 12000
    finetune:             # a long annealed finetune at fewer collocation points (the boundary error halves)
      steps: 32000
      pde_points: 2000
      lr: 2.0e-5
      lr_decay: 0.999875  # 2e-5 down to 3.7e-7
      relabel_every: 6400
      num_states: 2000
    verify:
      dt: 0.01
      integrator: rk4
  smoke:                  # the full 40 dimensions, tiny everything else
    mpc: {num_states: 40, batch_size: 20, samples: 16, iterations: 3}
    ground_truth: {grid: [41, 41], save_every: 0.05}
    model: {width: 32, hidden_layers: 2}
    train: {pde_points: 256, data_points: 64, checkpoint_every: 10, log_every: 5}
    pretrain: {steps: 20}
    curriculum: {steps: 40}
    finetune: {steps: 20, num_states: 40, batch_size: 20, dt: 0.02}
    verify: {epsilon: 0.05, beta: 1.0e-3, dt: 0.02, rounds: 3, volume_samples: 20000, candidate_batch: 5000,
             max_candidates: 200000, conformal_samples: 2000, conformal_levels: 20}
