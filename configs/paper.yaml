# The paper's training recipe (design brief section 2): AdamW, lr 5e-4, batch 256, weight decay
# 0.01, 2 warm-up epochs, 200 epochs, proprio noise std 0.005, brightness U(-0.1, 0.1),
# contrast U(0.8, 1.2), 2 cameras, frozen visual encoder, 32-step action chunks.
# The optimisation fields are the paper's; the model width/depth are this project's choice.
# With cached features (data.encoder_id set) the images were encoded before training, so only
# the proprio noise applies; brightness/contrast act when the policy encodes pixels itself.
#   torchrun --nproc_per_node=8 -m prism.train configs/paper.yaml data.path=data/CookMeat-full.hdf5
name: paper
output_dir: runs
seed: 0
model:
  policy: prism
  cameras: [robot0_agentview_center, robot0_eye_in_hand]
  d_model: 512
  n_layers: 8
  n_heads: 8
  local_layers: 2
  fusion_layers: 1
  head_hidden: 1024
  chunk_size: 32
  gate: mlp
data:
  memory_steps: 128      # window T; also the policy's memory budget n unless the policy fixes it (prism-nomem: n=1)
  path: data/demos.hdf5
  encoder_id: vit-mae:encoders/vit-mae   # frozen encoder written by `prism pretrain-encoder`
  cameras: [robot0_agentview_center, robot0_eye_in_hand]
  memory_stride: 4
  chunk_size: 32
train:
  epochs: 200
  batch_size: 256
  lr: 5.0e-4
  weight_decay: 0.01
  betas: [0.9, 0.95]
  warmup_epochs: 2
  grad_clip: 1.0
  augment:
    proprio_noise_std: 0.005
    brightness: [-0.1, 0.1]
    contrast: [0.8, 1.2]
  precision: bf16
  device: auto
  log_every: 50
  checkpoint_every: 2000
