# pcal's recipe for SalsaNext on syn2poss (SynLiDAR -> SemanticPOSS, 13 classes), source-only: the paper's Table 4 backbone on range images (the official code has no range-view network).
# No official config: the training recipe is the official MinkNet one (BIT-DA/Annotator
# configs/fully/minknet/syn2poss_src.yaml: SGD, LR_PER_SAMPLE 0.01, batch 16, the official schedule,
# CE with label smoothing 0.1 + Lovasz, clip 10, K + 1 outputs), the loss on every labelled
# point (the network's logits are per point).
# The range image is the target's (the Pandora's 40 beams): ASFDA and ADA fine-tune this model on it.
# The whole command: pcal train --config configs/salsanext/syn2poss/source-only.yaml --data SOURCE --out RUN --val TARGET
setting: source-only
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
  epochs: 10
  batch_size: 16
  lr_per_sample: 0.01
  name: official
loss:
  name: ce+lovasz
  label_smoothing: 0.1
  clip_grad_norm: 10.0
  over: points
