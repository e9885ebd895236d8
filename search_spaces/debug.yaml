description: >
  A few tiny trials that finish in minutes on 2 CPU cores: ResNet-18 at 128x256 on a
  small synthetic set. Exercises every part of the pipeline (both stages, stage cache,
  merge search, MLflow); the numbers mean little.
trial:
  shared:
    data: "synthetic:n=48,seed=0,val_size=12,test_size=12"
    width: 128
    model: {backbone: resnet18, compression: cphc, rnn_hidden: 64, rnn_layers: 1}
    optim: {epochs: 2, batch_size: 8, lr: 0.0005}
    workers: 0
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
