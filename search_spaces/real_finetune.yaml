description: >
  Fine-tuning on real rooms: both stages start from real_pretrain's checkpoints
  (init_checkpoint; by default the copies benchmarks/real_rooms.py writes under
  runs/real_rooms/real/, or --set initial.init_checkpoint=... --set refine.init_checkpoint=...)
  and train on the training rooms of the ZInD sample's by-room split (split_seed=2: rooms
  01, 02, 05, 07); validation room 08; test (test: true) the held-out room 06. Real images
  get the photometric augmentation. 256x512, ResNet-18.
trial:
  shared:
    data: "zind:../shared/data/zind_sample,selection=all,require_flat_ceiling=false,val_fraction=0.15,test_fraction=0.35,split_seed=2"
    width: 512
    model: {backbone: resnet18, compression: cphc, rnn_hidden: 128, rnn_layers: 1}
    optim: {epochs: 8, batch_size: 2, lr: 0.0001}
    augment: {photometric: true}
    select_fallback: depth_err_mean  # validation room 08 has no wall beyond 5 m: far_depth_err is undefined
    workers: 0
  initial: {init_checkpoint: runs/real_rooms/real/initial/last.pt}
  refine: {init_checkpoint: runs/real_rooms/real/refine/last.pt}
  overlays: 2
  test: true
space:
  merge.u_threshold: {choice: [0.2]}
search:
  num_samples: 1
  searcher: random
  seed: 0
  max_concurrent: 1
  points_to_evaluate: none
resources: {cpu: 2, gpu: 0}
failure: {max_failures: 0}
