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
  grid: [161, 241, 25]    # z, vz, K
  domain: [[-1.0, 4.0], [-12.0, 12.0], [0.0, 12.0]]
  scheme: weno5
  dissipation: global
  integrator: tvd_rk3
  cfl: 0.75
  save_every: 0.1
  dtype: float32

profiles:
  paper: {}
  cpu:
    mpc:
      num_states: 1000
      batch_size: 100
  smoke:
    mpc:
      num_states: 40
      batch_size: 20
      samples: 16
      iterations: 3
    ground_truth:
      grid: [41, 49, 3]
      domain: [[-1.0, 4.0], [-12.0, 12.0], [0.0, 12.0]]
      save_every: 0.3
      compile: false
