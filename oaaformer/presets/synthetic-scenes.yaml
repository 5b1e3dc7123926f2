# Built-in ray-cast room fragments (the 3DMatch-scale config, 2.5 cm voxels)
base: 3dmatch
name: synthetic-scenes
data: {dataset: synthetic-scenes}
# A linear warm-up over the first 100 steps (from 0.1x; GeoTransformer's 3DMatch schedule has none): without
# one, Adam's first full-size steps collapse the coarse features to one vector (every run from
# scratch so far; docs/benchmarks.md, "Coarse-feature collapse: a warm-up prevents it").
train: {iterations_per_epoch: 1000, warmup_steps: 100, warmup_factor: 0.1}
