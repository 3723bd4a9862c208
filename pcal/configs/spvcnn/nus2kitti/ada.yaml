# The official Annotator recipe: SPVCNN, nus2kitti (nuScenes -> SemanticKITTI, 7 classes), ADA: SemanticKITTI labels selected, nuScenes labels added.
# From BIT-DA/Annotator configs/ada/spvcnn/nus2kitti.yaml (SOURCE_EPOCH 30): NUM_EPOCHS 50, BATCH_SIZE_PER_GPU 8,
# LR_PER_SAMPLE 0.01, GRAD_NORM_CLIP 10, LABEL_SMOOTHING 0.1, VOXEL_SIZE 0.05; and the code:
#   train.py / train_active.py: LR = GPUs x BATCH_SIZE_PER_GPU x LR_PER_SAMPLE, SGD momentum
#     0.9, weight decay 1e-4, clip_grad_norm_(..., GRAD_NORM_CLIP), K + 1 outputs
#     (num_class = NUM_CLASSES + 1, IGNORE_LABEL 0), the loss on the 0.05 m voxels;
#   annotator/optim/__init__.py: linear_warmup_with_cosdecay, min_scale 0.001;
#   annotator/model/segmentor/voxel/*: CELoss (LABEL_SMOOTHING) + LovLoss, weights 1, 1.
#   train_active.py: selection online, inside the training step of epochs 0, 3, 6, 9, 12
#     (ACTIVE_FREQUENCY 3, ACTIVE_TIMES 5, SELECT_NUM 1), train-mode augmented forward;
#   annotator/active/sampler.py: get_point_in_voxel, (xyz / ACTIVE_VOXEL_SIZE).int()
#     (truncation), M = min(count of the top-1% voxel, MAX_POINT_PER_VOXEL 100).
#   *_voxel.py: a training voxel's features are its first point's (sparse_quantize's indices).
#   train_active_da.py: the source batch goes through the network every step; its loss
#     only for epochs < SOURCE_EPOCH (30).
# The whole command: pcal train --config configs/spvcnn/nus2kitti/ada.yaml --target TARGET --out RUN --init SOURCE_RUN/last.pt --source SOURCE
setting: ada
data:
  voxel_size: 0.05
  voxel_features: first
  augment: true
model:
  name: spvcnn
  width: 1.0
  outputs: k+1
schedule:
  epochs: 50
  batch_size: 8
  lr_per_sample: 0.01
  name: official
loss:
  name: ce+lovasz
  label_smoothing: 0.1
  clip_grad_norm: 10.0
  over: voxels
selection:
  strategy: vcd
  budget: 5
  per_round: 1
  rounds_every: 3
  voxel_size: 0.25
  rounding: trunc
  reduce: max
  mode: online
  point_cap: auto
ada:
  batch_size: 8
  epochs: 30
  keep_source_forward: true
