# Built-in synthetic survey over glacial/tectonic relief: subdued relief crossed by long
# parallel lineations, iceberg ploughmarks and fault scarps (docs/simulator.md). Along a
# lineation every place looks alike: a hard case for place recognition.
seed: 13
dataset:
  format: synthetic
simulation:
  preset: glacial
  sensors:
    quality: poor
submaps:
  keyframe_spacing_m: 50.0
  crop_half_size_m: 100.0   # d, as the deep preset (same AUV, same altitude)
