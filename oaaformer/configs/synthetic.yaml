# Built-in synthetic objects (the ModelNet-scale config; the demo's weights)
base: modelnet
name: synthetic
data: {dataset: synthetic}
train: {epochs: 40, max_iterations: null, iterations_per_epoch: 1000, scheduler: step, lr_decay: 0.95, lr_decay_steps: 1}
# tau_a / tau_lgr = the GT matching radius (0.05), not ModelNet's 0.1 (SPEC D15): chosen on the
# validation split with tools/tune_pose.py (docs/benchmarks.md, "Pose acceptance radius"). At 0.1
# a 5 deg error on a unit object still counts most correspondences as inliers.
pose: {acceptance_radius: 0.05}
