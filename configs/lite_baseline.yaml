# The memoryless baseline's recipe beside lite_switches.yaml (docs/training.md "Which baseline is
# fair"): the lite recipe with normalize_language only. The previous-action token stays, because
# for a policy without memory it is the only record of the past. Identical to
#   --recipe lite model.normalize_language=true
name: lite_baseline
output_dir: runs
seed: 0
model:
  policy: prism
  d_model: 128
  n_layers: 3
  n_heads: 4
  head_hidden: 256
  normalize_language: true  # instructions that differ in one number stay apart
data:
  memory_steps: 64      # window T; also the policy's memory budget n unless the policy fixes it (prism-nomem: n=1)
  path: data/demos.hdf5  # the grid sets each task's file
  encoder_id: patch4    # 2x2 grid of 4x4-pooled RGB patches per camera: 10 tokens per step
  memory_stride: 8       # 64 memory steps = 25.6 s: the longest lite cue-to-decision gap fits
  chunk_size: 16
  text_encoder: minilm   # the default "auto" picks MiniLM where it is installed; named so no run falls back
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
