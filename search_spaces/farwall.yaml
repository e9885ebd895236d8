description: >
  The far-wall sweep (issue 11), sized for 2 CPU cores (about 6-10 minutes a trial): ResNet-18
  + CPHC at 128x256 on 300 synthetic rooms, searching the refinement stage's nu, the corner
  weight lambda, the outward stretch range and the merge thresholds. Fixed settings from the
  far-wall study (docs/farwall.md): the refinement stage's floor term in metres
  (floor_weight metric, ours; 0.89x the initial stage's far-bin error against 1.60x for the
  paper's loss, one seed). Validation rooms are far-rich (far_frac 0.4) and the refinement
  checkpoint is chosen on far_depth_err, so the merge search and the selection see distant
  walls (a selection choice, not itself measured). The study's best option, warm-starting the
  refinement stage from the trial's initial stage (init_scope shared; 0.65x with metric,
  far_frac and cosine), needs the trial to pass its initial checkpoint and is not set here.
  Score the best trial on the far profile's test split with
  u2rle evaluate --data "synthetic:n=100,seed=11,profile=far,val_size=40,test_size=100".
trial:
  shared:
    data: "synthetic:n=300,seed=0,val_size=40,test_size=100"
    val_data: "synthetic:n=300,seed=0,far_frac=0.4,val_size=40,test_size=100,split=val"
    width: 256
    model: {backbone: resnet18, compression: cphc, rnn_hidden: 64, rnn_layers: 1}
    optim: {epochs: 6, batch_size: 8, lr: 0.0005}
    workers: 0
  initial:
    optim: {epochs: 10, schedule: cosine}
  refine:
    loss: {floor_weight: metric}
    select_metric: far_depth_err
  merge: {objective: depth_err_mean}
  overlays: 1
space:
  refine.loss.nu: {loguniform: [1.0, 10.0]}
  shared.loss.lam: {loguniform: [3.0, 30.0]}
  refine.augment.stretch_max: {uniform: [1.0, 3.0]}
  merge.u_threshold: {uniform: [0.0, 0.8]}
  merge.distance_threshold: {uniform: [0.0, 8.0]}
search:
  num_samples: 8
  searcher: optuna
  seed: 0
  max_concurrent: 2
  points_to_evaluate: paper
resources: {cpu: 1, gpu: 0}
failure: {max_failures: 1}
