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

profiles:
  paper:
    ground_truth:
      grid: [941, 681, 49]  # dz = 0.025, dvz = 0.05, dK = 0.25 (a GPU's size)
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
      grid: [48, 35, 3]
      compile: false
