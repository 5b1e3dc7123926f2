# Built-in synthetic objects (the ModelNet-scale config; the demo's weights)
base: modelnet
name: synthetic
data: {dataset: synthetic}
# Step decay with a linear warm-up over the first 100 steps (from 0.1x): it keeps the coarse features
# from collapsing even at 4x GeoTransformer's lr (docs/benchmarks.md, "Coarse-feature collapse: a warm-up prevents it").
train: {epochs: 40, max_iterations: null, iterations_per_epoch: 1000, scheduler: step, lr_decay: 0.95, lr_decay_steps: 1,
        warmup_steps: 100, warmup_factor: 0.1}
# FSR (the paper's estimator) by default, with tau_a = the GT matching radius (0.05) instead of
# ModelNet's 0.1; LGR keeps GeoTransformer's tau_lgr = 0.1. Chosen on the validation split with
# tools/tune_pose.py (docs/benchmarks.md, "Pose acceptance radius"): at 0.1 a 5 deg error on a
# unit-size object still leaves most correspondences inliers, so FSR cannot tell it from the truth.
pose: {method: fsr, acceptance_radius: 0.05, lgr_acceptance_radius: 0.1}
