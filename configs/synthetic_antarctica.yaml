# An Antarctica-sized synthetic survey (~78,000 pings x 256 beams, the size of the paper's
# antarctica_2019.cereal), read through the same auvlib .cereal path as the real file.
#   python -m bathyslam simulate configs/synthetic_antarctica.yaml --format auvlib -o data/antarctica_sim
#   python -m bathyslam run configs/synthetic_antarctica.yaml
# `benchmarks/bench_scale.py` simulates it at 10 %, 30 % and 100 % (simulation.scale 1.85, 6.3,
# 23) and runs configs/antarctica.yaml on each.
seed: 7
dataset:
  format: auvlib
  path: data/antarctica_sim/synthetic_antarctica.cereal
  truth: data/antarctica_sim/truth
simulation:
  preset: deep
  scale: 23                 # area factor over the demo survey: 24 lines of 5.8 km
  sensors:
    quality: poor
submaps:                    # as configs/antarctica.yaml: every other setting is a default
  keyframe_spacing_m: 50.0    # ~3,100 keyframes
  crop_half_size_m: 100.0
