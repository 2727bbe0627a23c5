# Seaward dataset, site "Wiggles Bank" (rivers and lakes; the paper's shallow-water data).
# One folder per site with odom.csv (ROS nav_msgs/Odometry exported to CSV) and pcds/<stamp>.pcd
# (one MBES ping per file, vehicle frame). The Seaward data set is published by its authors
# (see the paper's dataset references); download the "Wiggles Bank" site and fill in the folder, or pass
#   --set dataset.path=/path/to/wiggles_bank
seed: 0
dataset:
  format: seaward
  path: null                # FILL IN: folder holding odom.csv and pcds/
  fixes: null               # optional: GNSS / USBL fixes CSV (time, lat,lon or x,y, sigma_m)
submaps:
  keyframe_spacing_m: 5.0
  crop_half_size_m: 10.0    # d = 10 m for rivers and lakes
