# Stage `localizer` (Section 3.4, Table 3-1): the AtLoc-style camera localizer [60] and a
# PoseNet-style baseline (the same network without the attention block), both trained on
# the rendered landmark dataset and evaluated on its held-out test sequences.
# Sized so that both models train in about 10 minutes on 2 CPU cores (see the deviations).
seed: ${seed}
threads: 1                     # torch threads per process: never oversubscribes shared cores
workers: 2                     # the two variants train in parallel processes (2 cores)
variants: [atloc, posenet]     # atloc: with the self-attention block; posenet: without
model:
  widths: [16, 32, 64, 128]    # ResNet-style stages (AtLoc: ResNet-34, 64..512; here CPU-sized)
  blocks: 1                    # basic residual blocks per stage
  feat_dim: 256                # pooled feature vector (AtLoc: 2048)
  pool_grid: 1                 # 1: global average pooling, as AtLoc
  dropout: 0.1                 # AtLoc uses 0.5 on 2048-d features; 0.1 on our 256-d (deviations)
loss_init:                     # Sec. 3.4: alpha_0 = 0, beta_0 = 0, gamma_0 = -2
  alpha: ${paper.ch3.atloc_loss_init.alpha}
  beta: ${paper.ch3.atloc_loss_init.beta}
  gamma: ${paper.ch3.atloc_loss_init.gamma}
learning_rate: ${paper.ch3.learning_rate}   # Sec. 3.4: 0.001 (Adam, as AtLoc), the initial rate
lr_schedule: cosine            # decays the Sec. 3.4 rate to 0 over max_epochs (deviations)
weight_decay: 0.0              # AtLoc uses 5e-4; off here (deviations)
batch_size: 32
max_epochs: 15                 # both variants ~10 min on 2 idle cores
patience: 5                    # early stopping on the validation error
heading_length_m: ${paper.ch3.circle.r}     # 1 rad of heading error counts as 0.8 m (circle radius)
eval_batch_size: 64
saliency_per_landmark: 1       # test frames per landmark in fig_3_attention
