# pcal's recipe for SalsaNext on syn2poss (SynLiDAR -> SemanticPOSS, 13 classes), asfda: the paper's Table 4 backbone on range images (the official code has no range-view network).
# No official config: the training recipe is the official MinkNet one (BIT-DA/Annotator
# configs/al/minknet/syn2poss.yaml: SGD, LR_PER_SAMPLE 0.01, batch 16, from the source model, the official schedule,
# CE with label smoothing 0.1 + Lovasz, clip 10, K + 1 outputs), the loss on every labelled
# point (the network's logits are per point), 10 voxels per scan in 5 rounds of 2 as the paper's Table 4.
# The whole command: pcal train --config configs/salsanext/syn2poss/asfda.yaml --target TARGET --out RUN --init SOURCE_RUN/last.pt
setting: asfda
data:
  voxel_size: 0.05
  voxel_features: first
  augment: true
model:
  name: salsanext
  width: 1.0
  outputs: k+1
  range_rows: 40        # SemanticPOSS's Pandora: 40 beams
  range_cols: 1024
  fov_up: 7.0
  fov_down: -16.0
schedule:
  epochs: 50
  batch_size: 16
  lr_per_sample: 0.01
  name: official
loss:
  name: ce+lovasz
  label_smoothing: 0.1
  clip_grad_norm: 10.0
  over: points
selection:
  strategy: vcd
  budget: 10              # Table 4: 10 voxels per scan
  per_round: 2
  rounds_every: 3
  voxel_size: 0.25
  rounding: trunc
  reduce: max
  mode: online
  point_cap: auto
