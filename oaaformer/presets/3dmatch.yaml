# 3DMatch / 3DLoMatch (GeoTransformer's 3DMatch backbone: L=4, v=2.5 cm). The schema defaults are this preset.
name: 3dmatch
data: {dataset: 3dmatch, matching_radius: 0.05, point_limit: 30000, augment_noise: 0.005, augment_rotation: full}
