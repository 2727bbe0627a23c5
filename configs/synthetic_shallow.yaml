# Built-in synthetic survey, shallow preset: a river/lake surveyed by a surface boat
# (3-15 m of water, gentle slopes, sand waves, few distinct features).
seed: 11
dataset:
  format: synthetic
simulation:
  preset: shallow
  sensors:
    quality: poor
submaps:
  keyframe_spacing_m: 5.0
  crop_half_size_m: 10.0    # d, the paper's river/lake value
