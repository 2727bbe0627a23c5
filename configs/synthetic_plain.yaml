# Built-in synthetic survey over a sediment plain: smooth low relief, faint sand waves near
# the sonar's noise, rare features (docs/simulator.md). Little for any detector to hold on to.
seed: 17
dataset:
  format: synthetic
simulation:
  preset: plain
  sensors:
    quality: poor
submaps:
  keyframe_spacing_m: 50.0
  crop_half_size_m: 100.0   # d, as the deep preset (same AUV, same altitude)
