description: >
  Fine-tuning the EfficientNet-Lite0 stages of real_pretrain_lite0.yaml on real rooms without
  undoing what pre-training learned: lr 1e-4 for the compression, LSTM and heads, the encoder
  at a tenth of it (optim.encoder_lr_mult: 0.1, i.e. 1e-5: at 1e-4 on these few panoramas the
  pretrained initial stage lost 12 points of held-out 2D IoU, at 1e-5 it kept them) and its
  batch-norm statistics frozen (optim.freeze_encoder_bn: batches of 2 panoramas of one home
  are no estimate of them). Both stages start from the copies benchmarks/real_rooms.py writes
  (--out runs/real_rooms_lite0; or --set initial.init_checkpoint=... --set
  refine.init_checkpoint=...), train on the training rooms of the ZInD sample's by-room
  split (split_seed=2: rooms 01, 02, 05, 07), validate on room 08 and test (test: true) on the
  held-out room 06. Room 08 has no wall beyond 5 m, so the refinement stage's best.pt falls
  back to depth_err_mean (select_fallback). One validation panorama cannot choose a
  fine-tuning recipe, so the recipe and its length were chosen by leave-one-room-out
  cross-validation on the four training rooms (benchmarks/real_rooms.py --arms ftcv,
  docs/results.md): of lr 1e-4, lr 1e-4 with the encoder at 0.1 and frozen batch norm, and
  lr 1e-5, for 0-3 epochs, it chose the second for one epoch (2D IoU of the left-out rooms
  45.7 % against 44.9 % without fine-tuning; longer lost: 45.3 % at 2 epochs, 44.6 % at 3).
  The sweep space is the encoder's rate.
trial:
  shared:
    data: "zind:../shared/data/zind_sample,selection=all,require_flat_ceiling=false,val_fraction=0.15,test_fraction=0.35,split_seed=2"
    width: 512
    model: {backbone: efficientnet-lite0, compression: cphc, rnn_hidden: 128, rnn_layers: 1}
    optim: {epochs: 1, batch_size: 2, lr: 0.0001, encoder_lr_mult: 0.1, freeze_encoder_bn: true}
    augment: {photometric: true}
    select_fallback: depth_err_mean
    workers: 0
  initial: {init_checkpoint: runs/real_rooms_lite0/real/initial/last.pt}
  refine: {init_checkpoint: runs/real_rooms_lite0/real/refine/last.pt}
  overlays: 2
  test: true
space:
  merge.u_threshold: {choice: [0.2]}
  shared.optim.encoder_lr_mult: {choice: [0.1]}
search:
  num_samples: 1
  searcher: random
  seed: 0
  max_concurrent: 1
  points_to_evaluate: none
resources: {cpu: 2, gpu: 0}
failure: {max_failures: 0}
