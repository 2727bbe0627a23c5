# Built-in synthetic survey, deep-sea preset (Antarctica-like): the demo default.
# `python -m bathyslam run configs/synthetic.yaml` simulates it in memory and runs the pipeline;
# `python -m bathyslam dump-config configs/synthetic.yaml` shows every value the preset fills in.
seed: 7
dataset:
  format: synthetic
simulation:
  preset: deep
  sensors:
    quality: poor        # low-cost navigation: drift large enough that loop closure matters
submaps:
  keyframe_spacing_m: 50.0
  crop_half_size_m: 100.0   # d, the paper's deep-sea value
