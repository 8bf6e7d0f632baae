# Smallest useful run: a tiny PRISM on cached patch features, a few hundred steps on one CPU core.
#   prism train configs/tiny_cpu.yaml data.path=data/CookMeat-lite.hdf5
name: tiny_cpu
output_dir: runs
seed: 0
model:
  policy: prism
  d_model: 32
  n_layers: 3          # 1 local + 1 global + 1 fusion
  n_heads: 2
  head_hidden: 64
data:
  memory_steps: 8      # window T; also the policy's memory budget n unless the policy fixes it (prism-nomem: n=1)
  path: data/demos.hdf5
  encoder_id: patch4   # parameter-free frozen features, K=4 tokens of D=48 per camera
  memory_stride: 4
  chunk_size: 8
  in_memory: true
train:
  max_steps: 200
  batch_size: 8
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_steps: 20
  grad_clip: 1.0
  augment:
    proprio_noise_std: 0.005   # cached features: only the proprio noise applies
  device: cpu
  threads: 1
  log_every: 10
  checkpoint_every: 100
