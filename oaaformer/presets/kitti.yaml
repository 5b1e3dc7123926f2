# KITTI odometry (GeoTransformer's KITTI setting: L=5, v=0.3 m; sigma_d=4.8, d_h=128; radii 0.6 m)
name: kitti
data: {dataset: kitti, matching_radius: 0.6, point_limit: 30000, augment_noise: 0.01,
       augment_rotation: full, augment_scale: [0.8, 1.2], augment_shift: 2.0}
backbone: {num_stages: 5, init_voxel_size: 0.3, init_radius: 1.275, init_sigma: 0.6}
coarse: {input_dim: 2048, hidden_dim: 128, sigma_d: 4.8}
coarse_matching: {num_correspondences: 256, num_points_in_patch: 128}
point_matching: {topk: 2, mutual: true}   # GeoTr KITTI: mutual top-2
pose: {acceptance_radius: 0.6, ransac_distance: 0.3, ransac_n: 4}
loss: {log_scale: 40.0, positive_radius: 0.6}
train: {epochs: 160, lr_decay_steps: 4}
eval: {inlier_radius: 1.0, rre_threshold: 5.0, rte_threshold: 2.0}
