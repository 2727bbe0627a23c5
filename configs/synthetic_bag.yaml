# A simulated survey over a real seabed: the NAVO 2 m BAG grid of the Bering Strait (51-53 m
# deep, very flat, with the original survey's line artefacts) under a surface vessel.
# The grid is not part of bathyslam: set the path to it (here: the shared cut-outs beside a
# checkout), e.g. --set simulation.terrain.grid_path=/data/JD211_public_Release_1-4_UTM.bag
seed: 19
dataset:
  format: synthetic
simulation:
  preset: bag
  terrain:
    grid_path: ../shared/data/real/JD211_public_Release_1-4_UTM.bag
  sensors:
    quality: good  # a hydrographic vessel's motion sensor: the seabed's relief is a few cm
submaps:
  keyframe_spacing_m: 40.0
  crop_half_size_m: 80.0    # d: about the swath's half-width at 52 m with a 120 deg fan
