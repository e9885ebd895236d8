description: >
  The main job (bash run.sh): four tiny trials that finish in about a minute on 2 CPU cores,
  ResNet-18 at 64x128 on 48 synthetic rooms. Exercises every part of the pipeline (both
  stages, stage cache, merge search, MLflow, the champion model) and shows the method: the
  refinement stage is warm-started from the trial's initial stage (refine_init: initial)
  and trained with the floor term in metres (floor_weight: metric), both from the far-wall
  study (docs/farwall.md), so after one epoch it is better than the initial stage on far
  walls, and the searched merge takes it where the initial stage is unsure (most of the
  columns here) and is better on validation than either stage alone. The initial stage
  (3 epochs, batch 4, lr 2e-3: few steps, so a larger rate) is trained once and shared by
  every trial; trials differ in the refinement stage's nu and the fixed uncertainty
  threshold, so their objectives differ. Numbers this small mean little beyond that.
trial:
  shared:
    data: "synthetic:n=48,seed=0,val_size=12,test_size=12"
    width: 128
    model: {backbone: resnet18, compression: cphc, rnn_hidden: 64, rnn_layers: 1}
    optim: {epochs: 1, batch_size: 4, lr: 0.002}
    workers: 0
  initial:
    optim: {epochs: 3}
  refine:
    optim: {lr: 0.001}
    loss: {floor_weight: metric}
  refine_init: initial
  overlays: 2
space:
  refine.loss.nu: {uniform: [2.0, 8.0]}
  merge.u_threshold: {choice: [0.1, 0.2]}
search:
  num_samples: 4
  searcher: optuna
  seed: 0
  max_concurrent: 2
  points_to_evaluate: paper
resources: {cpu: 1, gpu: 0}
failure: {max_failures: 0}
