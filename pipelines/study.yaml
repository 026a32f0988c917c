# The study (Trabelsi, Beveridge, Blanchard; ../../shared/docs/STUDY.md) as one declared experiment:
#
#   lyftprep train --study pipelines/study.yaml            # the full study: ResNet-50, 2 epochs (needs a GPU)
#   lyftprep train --study pipelines/study.yaml --small    # minutes on a laptop CPU (synthetic data, tiny nets)
#
# Steps: build the catalog's noise settings → train the three models on the dataset's identities (and the
# track-based ones also on train.also_noise) → evaluate each under every noise setting and subset → report
# (Markdown tables, PNG figures, the train × eval matrix). Every step resumes: built shards
# are reused, a finished model is not retrained, a finished evaluation is reused. Paths are relative to this file.
# The evaluation protocol and every choice the paper leaves open: pipelines/PROTOCOL.md.
version: 1
name: tracking-noise
catalog: ../lyft.yaml             # the real dataset's catalog, written next to the repo's catalog.yaml by
                                  #   lyftprep init /data/lyft --out lyft.yaml
                                  # (one source per store, named after it: train.zarr → train, validate.zarr →
                                  # validate; see README, "The study, end to end")
train:
  source: train
  noise: none                     # models are trained on the train split's dataset identities (the study)
  also_noise:                     # ... and each track-based model also on each of these (buildable) settings: the
    - tracker-lyft-10hz           # report's train-setting × eval-setting matrix (training under noise, issue 26);
                                  # each setting adds two full trainings (track-based CNN, hybrid)
evaluate:
  source: validate                # the paper reports "on the validation dataset"; scoring the training source is
  allow_train_source: false       # refused unless this is true
  # lyft_source: validate_chopped_100   # + l5kit's metrics on the chopped set ("Lyft metrics" in the report): a
  #                                     # source with ground_truth:, which `lyftprep init` records once
  #                                     # `lyftprep chop DATASET_DIR/scenes/validate.zarr` has written it
  protocol: paper                 # paper: agents with all H = 50 future steps, FDE at step H (5 s);
                                  # available: lyftprep's earlier rule (any future step, FDE at the last one)
  noise: all                      # every setting the catalog declares (none, trackers, the sweep, the modes)
  subsets:                        # agent-index filters (the paper's §4.2)
    all: null
    fast: speed_mps > 3
    dense: speed_mps > 3 and nn_dist_m < 4
    non-dense: speed_mps > 3 and nn_dist_m > 10
  batch_size: 8
  workers: 2
models:
  trackfree: {inputs: trackfree, compact: true}     # compact: map + labels shipped, occupancy composed on the device
  trackbased: {inputs: trackbased, compact: true}   # + box vectors: displacement composed on the device
  hybrid: {inputs: hybrid, compact: true}
training:                         # the paper's §4: ResNet-50, batch 4, 2 epochs, Adam 1e-4 × 0.9 every 200 k
  backbone: resnet50
  alpha_at: 0.3                   # the ground-truth Laplace diversity b = α t + β (m/s, m; t in seconds) per
  beta_at: 0.05                   # direction: hyper-parameters the paper does not give; these (lyftprep's) give
  alpha_ct: 0.1                   # b_AT = 1.55 m and b_CT = 0.55 m at 5 s (PROTOCOL.md, "Loss")
  beta_ct: 0.05
  batch_size: 4
  epochs: 2
  lr: 1.0e-4
  lr_decay: 0.9
  lr_decay_every: 200000
  workers: 2
  checkpoint_every: 2000
  log_every: 200
out: ../runs/study
report: {dir: ../docs/img, prefix: study_, modes_p: 0.01, tracking_scores: true}

# The small variant: the same experiment on a synthetic train/validation pair (two synthetic sources, seeds 0 and 1)
# at 128² × 0.5 m/px (64 m square), a 32² output grid (2 m cells), 3 s horizon, every other frame; tiny backbones,
# a few epochs; the paper's protocol (agents with all 30 future steps). About 16 min on 2 shared CPU cores.
# The synthetic validation set has few tracks (~100), so switches at ≤ 2 % chance are rare: the modes are shown
# at 10 % and the sweep goes on to 50 and 100 %.
small:
  catalog:
    version: 1
    cache: cache                  # inside the run folder (the catalog is written there)
    sources:
      train:
        synthetic: {scenes: 6, seed: 0, frames: 248}
        split: train
      val:
        synthetic: {scenes: 2, seed: 1, frames: 248}
        split: validation
    features:
      raster_size_px: [128, 128]
      pixel_size_m: 0.5
      output_grid: 32
      history_steps: 11
      future_steps: 30
      frame_stride: 2
    noise:
      seed: 0
      settings:
        - none
        - idswitch-p0-1
        - idswitch-p0.01-1
        - idswitch-p0.02-1
        - idswitch-p0.05-1
        - idswitch-p0.1-1
        - idswitch-p0.2-1
        - idswitch-p0.5-1       # beyond the paper's 20 %: the synthetic set's switches are sparse (see above)
        - idswitch-p1-1
        - idswitch-p0.1-2
        - idswitch-p0.1-N
        - tracker-lyft-10hz
        # detection noise (issue 26), one sweep per family, built into the cache like the rest (the eval source
        # builds every setting; the train source only what is trained on): what the models are evaluated under
        - drop-p0                 # the detection path with nothing changed: equals `none`, a check
        - drop-p0.1
        - drop-p0.2
        - drop-p0.5
        - jitter-0m               # ditto
        - jitter-0.3m
        - jitter-1m
        - drop-p0.2+tracker-lyft-10hz   # the tracker on top of the noisy detections (its 0 point: tracker-lyft-10hz)
        - drop-p0.5+tracker-lyft-10hz
        - jitter-0.3m+tracker-lyft-10hz
        - jitter-1m+tracker-lyft-10hz
  train:                          # + 4 runs (track-based, hybrid on each): a switch row and a detection row
    source: train
    noise: none
    also_noise: [idswitch-p0.2-1, drop-p0.2+tracker-lyft-10hz]
  evaluate: {source: val, noise: all, workers: 0, batch_size: 16}
  training:
    backbone: tiny
    width: 32
    blocks: 3
    head_channels: 128
    batch_size: 8
    epochs: 4
    lr: 2.0e-3
    lr_decay_every: 50
    workers: 1
    threads: 1
    checkpoint_every: 100
    log_every: 50
  build: {workers: 2}
  out: ../runs/study-small
  report:
    dir: ../docs/img
    prefix: study_small_
    modes_p: 0.1
    perception_noise:             # the detection settings above, also scored as tracking on the eval source (the
      - drop-p0                   # prediction models are evaluated on them as on every catalog setting)
      - drop-p0.1
      - drop-p0.2
      - drop-p0.5
      - jitter-0m
      - jitter-0.3m
      - jitter-1m
      - drop-p0.2+tracker-lyft-10hz
      - drop-p0.5+tracker-lyft-10hz
      - jitter-0.3m+tracker-lyft-10hz
      - jitter-1m+tracker-lyft-10hz
