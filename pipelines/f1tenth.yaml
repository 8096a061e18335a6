# 7-D F1TENTH race car (paper Sec. IV-D, spec 5.3): the single-track model on a track, avoid its walls, T = 1 s.
# The default track is the project's own (systems/tracks/circuit.yaml); the f1tenth_gym example map loads with
#   --set system_params.map=PATH/example_map.yaml --set system_params.start=[0.0,0.0]
# What differs from the defaults; top level: the reference run (spec 5.3: about 5 h on an RTX 4090).
system: f1tenth
case:                     # how the case is run and shown (reachcli/run/case.py): not part of the config's digest
  plot: {x: x, y: y, slices: [all], rollouts: 12, background: systems.f1tenth:track_map}
  filter:                 # the learned value as a safety filter (reach filter)
    nominal: systems.f1tenth:pure_pursuit        # (system) -> controller (t, x) -> u
    start_states: systems.f1tenth:racing_poses   # (system, n, generator, device) -> [n, 7]
    pipeline: true        # the pipeline ends with `reach filter`
  paper:
    compare: {vanilla: "0.00, 2.0 h", distillation: "0.00, 4.5 h", neural_cbf: "167.14 learned, 20 h",
              proposed: "76.08, 5.0 h"}
    ablation: "paper (F1Tenth): full 76.08%, no finetuning 66.53%, no pretraining 65.61%, no time curriculum 0.00%"

mpc:
  num_states: 300000      # 30 batches of 10,000 (the reference's num_MPC_batches x MPC_batch_size)
  batch_size: 10000
  iterations: 20          # R
model:
  width: 512
  output_scale: 75.0      # value_var / 0.02 with the reference's value_var 1.5
train:
  pde_points: 65000       # the paper's table (the reference code: numpoints 30,000)
  checkpoint_every: 1000
  log_every: 100
pretrain:
  steps: 20000
curriculum:
  steps: 200000
finetune:
  steps: 10000
filter:
  margin: 0.1             # the filters keep V above the verified delta (or 0) + this: 0 grazes the walls in discrete time
  # the lookahead, measured against its alternatives on the cpu values (benchmarks/LOG.md, "the F1TENTH filter",
  # "the lookahead's selection"): 1 s of held controls (16: the nominal, the safe control, the box's 9 corners /
  # edges / centre, 5 perturbations) integrated by Euler at 0.1 s inside the filter (the car itself: RK4 at
  # filter.dt); a failing nominal is replaced by the closest candidate that clears the level (the default select)
  lookahead_steps: 10
  lookahead_dt: 0.1
  lookahead_integrator: euler
  lookahead_samples: 16
  lookahead_policy: false # grad V's policy is the value's weak part here (LOG "Diagnosis"); a gradient per step
verify:
  slices:
    # the paper's Fig. 5 state (spec 5.3: (., ., 0, 8, 0, 0, 0)), heading as the slice parameter
    v8-east: {delta: 0.0, v: 8.0, psi: 0.0, psidot: 0.0, beta: 0.0}
    v8-north: {delta: 0.0, v: 8.0, psi: 1.5707963, psidot: 0.0, beta: 0.0}

profiles:
  paper: {}
  cpu:                    # a 2-core CPU, the filter evaluation included; benchmarks/LOG.md has the tuning
    filter:
      model: curriculum   # at this budget the finetune lowers V at racing poses below the MPC's cost (LOG "Diagnosis")
    mpc:
      num_states: 5000
      batch_size: 1000
      iterations: 10
    model:
      width: 128
    train:
      pde_points: 8000
      data_points: 2000
      lr: 5.0e-5
      checkpoint_every: 500
      log_every: 50
    pretrain:
      steps: 2000
    curriculum:
      steps: 10000
    finetune:
      steps: 1500
      lr: 1.0e-5
      num_states: 5000
      batch_size: 1000
      dt: 0.01
    verify:
      dt: 0.01
      integrator: rk4
  smoke:                  # seconds: for tests
    mpc: {num_states: 40, batch_size: 20, samples: 16, iterations: 3}
    model: {width: 32, hidden_layers: 2}
    train: {pde_points: 256, data_points: 64, checkpoint_every: 10, log_every: 5}
    pretrain: {steps: 10}
    curriculum: {steps: 20}
    finetune: {steps: 10, num_states: 40, batch_size: 20, dt: 0.02}
    verify: {epsilon: 0.05, beta: 1.0e-3, dt: 0.02, rounds: 2, volume_samples: 20000, candidate_batch: 5000,
             max_candidates: 200000, conformal_samples: 2000, conformal_levels: 20}
    filter: {episodes: 4, horizon: 2.0, dt: 0.02, latency_samples: 10, certify_samples: 40}  # every filter, seconds
