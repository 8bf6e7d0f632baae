# The memoryless baseline's recipe beside lite_switches.yaml (docs/training.md "Which baseline is
# fair"): the lite recipe with normalize_language only. The previous-action token stays, because
# for a policy without memory it is the only record of the past. Identical to
#   --recipe lite model.normalize_language=true
base: lite.yaml
name: lite_baseline
model:
  normalize_language: true  # instructions that differ in one number stay apart
