# A very small scene-scale model (2.5 cm voxels) for CPU smoke runs at scene scale (not a paper configuration).
base: synthetic-scenes
name: tiny-scenes
backbone: {init_dim: 16, output_dim: 32, group_norm: 8}
coarse: {input_dim: 256, hidden_dim: 32, output_dim: 32, num_heads: 2, blocks: [self, cross]}
fine: {hidden_dim: 32, num_heads: 2, blocks: [self, cross]}
coarse_matching: {num_points_in_patch: 32, num_correspondences: 64, num_targets: 32}
point_matching: {num_iterations: 20}
