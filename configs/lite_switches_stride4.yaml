# lite_switches replanning every 4 control steps (0.2 s) instead of 8, with twice the memory steps so
# that it remembers the same 25.6 s (docs/results.md "Replanning every 0.2 s"). About twice the
# training compute per step. On the eight lite tasks it helped MicrowaveBreadsticks and
# WashAndReturnToOriginalSpot, and was no better on WashAndReturnToContainer and RetrieveOil over two
# training seeds each: choose it per task on validation seeds, not as the default. Identical to
#   --recipe lite_switches data.memory_stride=4 data.memory_steps=128
base: lite_switches.yaml
name: lite_switches_stride4
data:
  memory_stride: 4    # a new chunk every 0.2 s, its first 4 actions executed
  memory_steps: 128   # 128 x 0.2 s = 25.6 s, lite's span at stride 8
