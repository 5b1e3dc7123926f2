# ModelNet / ModelLoNet (GeoTransformer's ModelNet setting: L=3, v=0.05 object units, fine level = input level)
name: modelnet
data: {dataset: modelnet, matching_radius: 0.05, point_limit: null, augment_noise: 0.0, augment_rotation: modelnet, units: object}
backbone: {num_stages: 3, init_voxel_size: 0.05, init_radius: 0.125, init_sigma: 0.1}
coarse: {input_dim: 512}
coarse_matching: {num_correspondences: 128, num_points_in_patch: 128}
fine: {fine_level: 1}
pose: {acceptance_radius: 0.1, ransac_distance: 0.05, ransac_n: 3}
train: {epochs: 400, max_iterations: 400000, scheduler: cosine_warmup, warmup_steps: 10000}
eval: {rre_threshold: 5.0, rte_threshold: 0.1}
