# lyftprep's default catalog: the embedded synthetic Lyft-style sample (generated on first use), every feature
# the study's three models consume, and every noise setting the study evaluates.
# `lyftprep build` builds it; `lyftprep init DATASET_DIR` writes one like it for the real dataset.
version: 1
cache: .lyftprep/cache          # relative to this file; a local path or an fsspec URL
sources:
  sample:
    synthetic: {scenes: 8, seed: 0, frames: 248}
    split: train
features:                        # the study's input: 512 × 512 at 0.25 m/px, 10 past + present, 5 s future
  raster_size_px: [512, 512]
  pixel_size_m: 0.25
  ego_center: [0.5, 0.5]
  history_steps: 11
  future_steps: 50
  output_grid: 128
  filter_threshold: 0.5
  min_history_frames: 1
  min_future_frames: 1
  frame_stride: 1
noise:
  seed: 0
  settings:
    - none
    - tracker-nuscenes-verbatim
    - tracker-lyft-10hz
    - include: pipelines/noise_sweep.yaml
shards:                          # the default, 2048 samples a shard, suits real datasets; the 8-scene sample
  samples_per_shard: 512         # is cut into 4 shards so that every core of a small machine works on it
# User-defined detection-noise families by name, used as hook(<name>[,k=v...]) in a composition (issue 26;
# lyftprep/tracking/perception.py): name → module:function, decorated @noise_hook(version=...). Installed
# packages may register names too, in the entry point group `lyftprep.noise`; a name declared here wins.
# noise_hooks:
#   shift: mypkg.noise:shift_east
