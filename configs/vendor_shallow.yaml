# A survey file (or several) as acquisition and processing software write them: GSF, Kongsberg
# .all (either byte order) / .kmall. The format is guessed from the suffix, geographic
# positions go to the UTM zone of the first fix (or set dataset.crs, e.g. EPSG:32631), and the
# products (GeoTIFF depth grids, LAZ soundings) come out in that CRS. Shallow water (tens of
# metres): d = 10 m as for the paper's rivers and lakes; for deep water use vendor_deep.yaml.
#   python -m bathyslam run configs/vendor_shallow.yaml --set dataset.path=/data/line_0001.kmall
seed: 0
dataset:
  format: auto
  path: null                # FILL IN: the survey file
  fixes: null               # optional: GNSS / USBL fixes CSV (time, lat,lon or x,y, sigma_m)
  crs: auto
submaps:
  keyframe_spacing_m: 5.0
  crop_half_size_m: 10.0
