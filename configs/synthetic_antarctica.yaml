# An Antarctica-sized synthetic survey (~78,000 pings x 256 beams, the size of the paper's
# antarctica_2019.cereal), read through the same auvlib .cereal path as the real file.
#   python -m bathyslam simulate configs/synthetic_antarctica.yaml --format auvlib -o data/antarctica_sim
#   python -m bathyslam run configs/synthetic_antarctica.yaml
# `benchmarks/bench_scale.py` runs it at 10 %, 30 % and 100 % (simulation.scale 2.3, 6.9, 23).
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
submaps:
  keyframe_spacing_m: 100.0   # crops 2 d = 200 m wide still overlap by half; ~1,550 keyframes
  crop_half_size_m: 100.0
pcss:
  retrieval_top_k: 8          # score each keyframe against its 8 most plausible revisits only
verification:
  max_per_query: 2            # register the 2 best loops of each keyframe (highest Gamma)
