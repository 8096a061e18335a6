# Parameterized vertical drone (paper Sec. IV-A): state (z, vz, K), avoid the ground and the ceiling, T = 1.2 s.
# What differs from the defaults (reachcli/config.py, systems/drone2d.py); top level: the reference run.
system: drone2d
case:                     # how the case is run and shown (reachcli/run/case.py): not part of the config's digest
  plot: {x: z, y: vz, fix: {K: 12}, labels: true}
  filter: {nominal: systems.drone2d:full_thrust}  # for `reach filter`; the pipeline does not run it
  paper:                  # the paper's Table II (recovered volume %, the CBF's learned volume) and Table III
    compare:
      vanilla: "0.00 (MSE 7.81), 0.05 h"
      distillation: "0.00 (MSE 0.41), 0.1 h"
      neural_cbf: "NA (31.28 learned at K = 12), 0.3 h"
      proposed: "24.62 (56.51 at K = 12), 0.1 h"
    ablation: "paper (vertical drone): full 24.62%, no finetuning 24.37%, no pretraining 24.00%, no time curriculum
      23.50%; no refinement 20.04% (MSE 0.2285)"

mpc:
  noise_std: [1.4142136]  # the reference's eps_var = 2 used as a variance
ground_truth:
  # z, vz, K; the domain holds every trajectory that starts in the box within T, so the box's edge
  # never makes an inside state look safer (benchmarks/groundtruth_convergence.py)
  grid: [471, 341, 25]    # dz = 0.05, dvz = 0.1, dK = 0.5
  domain: [[-13.0, 10.5], [-17.0, 17.0], [0.0, 12.0]]
  dissipation: local
curriculum:
  refine_every: 0.24      # H_R: the reference's value for the drones (the paper's text: 0.2)
verify:
  slices:
    K=12: {K: 12.0}
filter:                   # `make artifacts/drone2d/cpu/filter.json`: full thrust up, filtered, over the value's T
  horizon: 1.2            # V certifies 1.2 s: with K < g every drone reaches the ground some time after

profiles:
  paper:
    ground_truth:
      grid: [941, 681, 49]  # dz = 0.025, dvz = 0.05, dK = 0.25 (a GPU's size)
  cpu:                    # about 12 minutes on a 2-core CPU
    mpc:
      num_states: 5000    # MPC is cheap next to training; sparse labels left the deep unsafe states unfit
      batch_size: 1000
      iterations: 20      # less suboptimal labels: their bias pulls V down
      integrator: rk4     # labels without Euler's O(dt) bias (the MSE is against continuous time)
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
      lr: 1.0e-5          # at the paper's 1e-6 the policy labels barely move V in 1,350 steps
    verify:
      dt: 0.01
      integrator: rk4
  smoke:                  # seconds: for tests
    mpc: {num_states: 40, batch_size: 20, samples: 16, iterations: 3}
    model: {width: 32, hidden_layers: 2}
    train: {pde_points: 256, data_points: 64, checkpoint_every: 10, log_every: 5}
    pretrain: {steps: 20}
    curriculum: {steps: 40}
    finetune: {steps: 20, num_states: 40, batch_size: 20, dt: 0.01}
    verify: {epsilon: 0.05, beta: 1.0e-3, dt: 0.02, rounds: 3, volume_samples: 20000, candidate_batch: 5000,
             max_candidates: 200000, conformal_samples: 2000, conformal_levels: 20}
    ground_truth: {grid: [48, 35, 3], compile: false}
