description: >
  The far-wall sweep (issue 11), sized for 2 CPU cores: ResNet-18 + CPHC at 128x256 on
  synthetic rooms, searching the refinement stage's nu, the corner weight lambda, the
  outward stretch range and the merge thresholds. Validation is far-rich (the far_frac
  option of the synthetic set) so that the merge search and the best trial see distant
  walls; score the best trial on the far profile's test split with
  `u2rle evaluate --data "synthetic:n=100,seed=11,profile=far,val_size=40,test_size=100"`.
  Fixed settings are the far-wall study's choices (docs/farwall.md).
trial:
  shared:
    data: "synthetic:n=300,seed=0,val_size=40,test_size=100"
    # far-rich validation for both stages: the merge is chosen on one validation set
    val_data: "synthetic:n=300,seed=0,far_frac=0.4,val_size=40,test_size=100,split=val"
    width: 256
    model: {backbone: resnet18, compression: cphc, rnn_hidden: 64, rnn_layers: 1}
    optim: {epochs: 6, batch_size: 8, lr: 0.0005, schedule: cosine}
    workers: 0
  initial:
    optim: {epochs: 10}
  refine:
    data: "synthetic:n=300,seed=0,far_frac=0.4,val_size=40,test_size=100"
    loss: {floor_weight: depth}
  merge: {objective: depth_err_mean}
  overlays: 1
space:
  refine.loss.nu: {loguniform: [1.0, 10.0]}
  shared.loss.lam: {loguniform: [3.0, 30.0]}
  refine.augment.stretch_max: {uniform: [1.5, 3.0]}
  merge.u_threshold: {uniform: [0.0, 0.6]}
  merge.distance_threshold: {uniform: [2.0, 8.0]}
search:
  num_samples: 8
  searcher: optuna
  seed: 0
  max_concurrent: 2
  points_to_evaluate: paper
resources: {cpu: 1, gpu: 0}
failure: {max_failures: 1}
