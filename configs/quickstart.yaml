# The quickstart's recipe: a small PRISM on cached frozen features, trains in a few minutes
# on a CPU (d=128, 3 layers, n=16 memory steps at 5 Hz, batch 16).
#   prism train configs/quickstart.yaml data.path=data/quickstart/CookMeat-lite.hdf5
# The memoryless comparison is the same file with model.policy=prism-nomem name=quickstart_nomem.
name: quickstart
output_dir: runs
seed: 0
model:
  policy: prism
  d_model: 128
  n_layers: 3
  n_heads: 4
  head_hidden: 256
data:
  memory_steps: 16      # window T; also the policy's memory budget n unless the policy fixes it (prism-nomem: n=1)
  path: data/quickstart/demos.hdf5
  encoder_id: patch16
  memory_stride: 4
  chunk_size: 16
  in_memory: true
train:
  max_steps: 600
  batch_size: 16
  lr: 5.0e-4
  weight_decay: 0.01
  warmup_steps: 50
  grad_clip: 1.0
  augment:
    proprio_noise_std: 0.005
  device: cpu
  threads: 1
  log_every: 20
  checkpoint_every: 200
