# The quickstart's recipe: a small PRISM on cached frozen features that trains in minutes on a
# CPU (d=128, 3 layers = 1 local + 1 global + 1 fusion; windows of 64 memory steps at 5 Hz,
# i.e. 12.8 s of history, enough to span a lite episode; batch 8; 2000 steps).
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
  memory_steps: 64      # window T; also the policy's memory budget n unless the policy fixes it (prism-nomem: n=1)
  path: data/quickstart/demos.hdf5
  encoder_id: patch4    # 2x2 grid of 4x4-pooled RGB patches per camera: 10 tokens per step
  memory_stride: 4
  chunk_size: 16
  in_memory: true
  windows: cover        # whole-demo windows (one per stride phase): late steps weigh as much as early ones
train:
  max_steps: 2000
  batch_size: 8
  lr: 5.0e-4
  weight_decay: 0.01
  warmup_steps: 50
  grad_clip: 1.0
  augment:
    proprio_noise_std: 0.01
  device: cpu
  threads: 1
  log_every: 20
  checkpoint_every: 200
