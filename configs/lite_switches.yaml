# The lite recipe with both small-data switches (README "The switches on all eight lite tasks";
# docs/training.md "Small-data switches"): the previous-action token is never read, and each
# instruction-embedding dimension is standardised over the training demos. Identical to
#   --recipe lite model.prev_action_drop=1.0 model.normalize_language=true
# For a memoryless baseline use lite_baseline.yaml: without its previous action it has no record of the past.
base: lite.yaml
name: lite_switches
model:
  prev_action_drop: 1.0     # never read the previous action: no copycat shortcut
  normalize_language: true  # instructions that differ in one number stay apart
