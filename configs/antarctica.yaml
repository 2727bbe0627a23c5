# The paper's Antarctica dataset: an auvlib .cereal archive of std_data::mbes_ping
# (antarctica_2019.cereal, ~78,000 pings, 1.46 GB). It is distributed by the authors of the
# paper (Jung et al., RA-L 2025) with their loop-detection code; the pings' own navigation is
# used as the dead-reckoned trajectory. Fill in the path, or pass
#   --set dataset.path=/path/to/antarctica_2019.cereal
seed: 0
dataset:
  format: auvlib
  path: null                # FILL IN: path to antarctica_2019.cereal
  fixes: null               # optional: GNSS / USBL fixes CSV (time, lat,lon or x,y, sigma_m)
submaps:
  keyframe_spacing_m: 50.0
  crop_half_size_m: 100.0   # d = 100 m for the deep sea
