description: >
  The far-wall sweep (issue 11), sized for 2 CPU cores (one initial stage, then about 10 minutes a trial): ResNet-18
  + CPHC at 128x256 on 300 synthetic rooms, searching the refinement stage's nu, the corner
  weight lambda, the outward stretch range and the merge thresholds. Fixed settings are the
  far-wall study's best variant (docs/farwall.md, "combo_long"): the refinement stage trains on
  rooms of which 40 % come from the far profile (far_frac, ours), with the floor term in
  metres (floor_weight metric, ours) and a cosine schedule over 12 epochs (twice the
  first study's 6; over three seeds the merge's 5-10 m error is 0.55 +- 0.03 of the
  initial stage's). Validation rooms are
  far-rich too (120 rooms, 40 % far), so the merge search and the refinement checkpoint see
  distant walls. The study's
  other winning option, warm-starting the refinement stage from the trial's initial stage
  (refine_init: initial, ours), is set too.
  Selection is safe by construction (issue 24): the merge and the refinement checkpoint are
  chosen on far_depth_err_safe (u2rle/objectives.py), the lowest far-wall error of the
  merge on validation subject to no 0-4 m depth bin more than 1 % worse than the initial
  stage's; a sampled (u, d) pair that violates it is replaced by the better feasible one of
  the paper's 0.2 m / 5 m and merging nothing (the trial records merge/fallback), so a
  policy that switches the distance gate off to win far walls is never chosen. The ASHA
  fidelity, the best trial, the registry and the report read the same objective. The
  refinement stage falls back to depth_err_mean for best.pt if its validation rooms had no
  wall beyond 5 m (select_fallback; refused otherwise).
  The corner weight lambda is searched for the refinement stage only, so every trial shares
  one initial stage (the stage cache trains it once). The best trial, chosen on validation,
  is scored on the far profile's test split (test_data), logged to the parent run as test/*.
trial:
  shared:
    data: "synthetic:n=300,seed=0,val_size=40,test_size=100"
    # far-rich validation for both stages: the merge is chosen on one validation set
    val_data: "synthetic:n=300,seed=0,far_frac=0.4,val_size=120,test_size=100,split=val"
    width: 256
    model: {backbone: resnet18, compression: cphc, rnn_hidden: 64, rnn_layers: 1}
    optim: {epochs: 6, batch_size: 8, lr: 0.0005, schedule: cosine}
    workers: 0
  initial:
    optim: {epochs: 10}
  refine:
    data: "synthetic:n=300,seed=0,far_frac=0.4,val_size=40,test_size=100"
    optim: {epochs: 12}
    loss: {floor_weight: metric}
    select_metric: far_depth_err
    select_fallback: depth_err_mean
  merge: {objective: far_depth_err_safe}
  refine_init: initial
  test_data: "synthetic:n=100,seed=11,profile=far,val_size=40,test_size=100"
  overlays: 1
space:
  refine.loss.nu: {loguniform: [1.0, 10.0]}
  refine.loss.lam: {loguniform: [3.0, 30.0]}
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
