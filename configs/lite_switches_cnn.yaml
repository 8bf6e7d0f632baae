# lite_switches with a trainable CNN instead of frozen patch4 features (docs/results.md "A trainable
# visual encoder"): the policy encodes each camera's pixels itself, end to end, with the paper's
# brightness / contrast augmentation. The same 4 tokens per camera as patch4. Collect at 64 px
# (remembench collect --camera-size 64); on a 2-core CPU one 2000-step run took ~75 min against ~15 for
# patch4 (208-256 against 966-1142 supervised timesteps/s, benchmarks/results/trainable_cnn.json).
#   prism train configs/lite_switches_cnn.yaml data.path=DEMOS.hdf5
#   prism eval runs/lite_switches_cnn/policy --task TASK --trials 20    (renders at the policy's 64 px)
base: lite_switches.yaml
name: lite_switches_cnn
model:
  vision_encoder: cnn
  cnn_width: 16          # 16-32-64-64 channels
  tokens_per_camera: 4
  feature_dim: 64
data:
  encoder_id: null       # pixels, not a feature cache
train:
  augment:
    brightness: [-0.1, 0.1]   # the paper's U(-0.1, 0.1)
    contrast: [0.8, 1.2]      # and U(0.8, 1.2)
