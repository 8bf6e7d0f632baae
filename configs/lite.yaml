# The lite-task grid recipe (README "All eight lite tasks"): the quickstart's recipe with memory
# stride 8 and MiniLM instructions, one recipe for every task and policy. Identical to
#   --recipe quickstart data.memory_stride=8 data.text_encoder=minilm
# which is how the README's grids were run (tests/test_train.py checks the two agree).
#   prism experiment grid --tasks RetrieveFruit --policies prism prism-nomem --episodes 50 --trials 20 \
#       --eval-seeds 0 --perturb 0.15 --recipe lite --out outputs/grid
# `prism train configs/lite.yaml --print-config` shows the whole resolved config.
base: quickstart.yaml
name: lite
data:
  memory_stride: 8       # 64 memory steps = 25.6 s: the longest lite cue-to-decision gap fits
  text_encoder: minilm   # the default "auto" picks MiniLM where it is installed; named so no run falls back
