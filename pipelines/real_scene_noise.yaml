# The real Lyft sample scene (../shared/data/lyft-sample) with one detection-noise setting built into a cache: the
# README's animation is drawn from it, so it shows what a model trained or evaluated on the setting gets:
#
#   lyftprep build --catalog pipelines/real_scene_noise.yaml
#   lyftprep render --catalog pipelines/real_scene_noise.yaml --noise drop-p0.1+jitter-0.3m+fp-r2+tracker-nuscenes-verbatim \
#       --animate docs/img/noise_drop_jitter_fp_verbatim.gif --step 2 --fps 5
#
# Small features (the render draws the scene's boxes, not the samples): the build takes seconds.
version: 1
cache: ../runs/real-scene-noise/cache
sources:
  real: {store: ../../shared/data/lyft-sample/single_scene.zarr, split: validation}
features: {raster_size_px: [128, 128], pixel_size_m: 0.5, output_grid: 32, future_steps: 30, frame_stride: 2}
noise:
  seed: 0
  settings: [none, drop-p0.1+jitter-0.3m+fp-r2+tracker-nuscenes-verbatim]
