# The official Annotator recipe: MinkNet, syn2kitti (SynLiDAR -> SemanticKITTI, 19 classes), source-only on SynLiDAR.
# From BIT-DA/Annotator configs/fully/minknet/syn2kitti_src.yaml: NUM_EPOCHS 10, BATCH_SIZE_PER_GPU 16,
# LR_PER_SAMPLE 0.01, GRAD_NORM_CLIP 10, LABEL_SMOOTHING 0.1, VOXEL_SIZE 0.05; and the code:
#   train.py / train_active.py: LR = GPUs x BATCH_SIZE_PER_GPU x LR_PER_SAMPLE, SGD momentum
#     0.9, weight decay 1e-4, clip_grad_norm_(..., GRAD_NORM_CLIP), K + 1 outputs
#     (num_class = NUM_CLASSES + 1, IGNORE_LABEL 0), the loss on the 0.05 m voxels;
#   annotator/optim/__init__.py: linear_warmup_with_cosdecay, min_scale 0.001;
#   annotator/model/segmentor/voxel/*: CELoss (LABEL_SMOOTHING) + LovLoss, weights 1, 1.
#   *_voxel.py: a training voxel's features are its first point's (sparse_quantize's indices).
# The whole command: pcal train --config configs/minkunet/syn2kitti/source-only.yaml --data SOURCE --out RUN --val TARGET
setting: source-only
data:
  voxel_size: 0.05
  voxel_features: first
  augment: true
model:
  name: minkunet
  width: 1.0
  outputs: k+1
schedule:
  epochs: 10
  batch_size: 16
  lr_per_sample: 0.01
  name: official
loss:
  name: ce+lovasz
  label_smoothing: 0.1
  clip_grad_norm: 10.0
  over: voxels
