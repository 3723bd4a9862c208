# pcal's recipe for PolarNet on syn2poss (SynLiDAR -> SemanticPOSS, 13 classes), source-only: the paper's Table 4 backbone on a polar BEV grid (annotator/model/segmentor/bev/polarnet, its grid and bounds from synlidar_bev.py).
# No official config: the training recipe is the official MinkNet one (BIT-DA/Annotator
# configs/fully/minknet/syn2poss_src.yaml: SGD, LR_PER_SAMPLE 0.01, batch 16, the official schedule,
# CE with label smoothing 0.1 + Lovasz, clip 10, K + 1 outputs), the loss on every labelled
# point (the network's logits are per point).
# The whole command: pcal train --config configs/polarnet/syn2poss/source-only.yaml --data SOURCE --out RUN --val TARGET
setting: source-only
data:
  voxel_size: 0.05
  voxel_features: first
  augment: true
model:
  name: polarnet
  width: 1.0
  outputs: k+1
  polar_rho_cells: 480
  polar_phi_cells: 360
  polar_z_cells: 32
  polar_rho_min: 3.0
  polar_rho_max: 50.0
  polar_z_min: -3.0
  polar_z_max: 1.5
schedule:
  epochs: 10
  batch_size: 16
  lr_per_sample: 0.01
  name: official
loss:
  name: ce+lovasz
  label_smoothing: 0.1
  clip_grad_norm: 10.0
  over: points
