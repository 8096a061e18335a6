"""Value labels in one place: sampling-based MPC (Alg. 1), bootstrapping along its trajectories (Remark 2),
and the labels a learned value function guides (refinement, the finetune's policy labels)."""
