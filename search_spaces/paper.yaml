description: >
  The paper's settings as the centre of the space: 512x1024 panoramas, ResNet-50 + CPHC,
  batch 40, 60 epochs, lambda 10, nu 5, outward stretch U(1, 2.5), merge 0.2 m / 5 m (the
  first trial evaluates exactly these). Sized for a GPU cluster: point `data` at ZInD
  (e.g. --set shared.data=zind:/data/zind) and give every trial one GPU.
trial:
  shared:
    data: "synthetic:n=20000,seed=0,val_size=2458,test_size=2458"
    width: 1024
    model: {backbone: resnet50, compression: cphc}
    optim: {epochs: 60, batch_size: 40, lr: 0.0001}
    precision: bf16
    channels_last: true
    workers: 8
  merge: {objective: depth_err_mean}
space:
  shared.loss.lam: {loguniform: [3.0, 30.0]}
  refine.loss.nu: {loguniform: [1.5, 15.0]}
  refine.augment.stretch_max: {uniform: [1.5, 3.5]}
  merge.u_threshold: {uniform: [0.05, 0.6]}
  merge.distance_threshold: {uniform: [3.0, 8.0]}
search:
  num_samples: 32
  searcher: optuna
  seed: 0
  max_concurrent: 8
  points_to_evaluate: paper
  scheduler: {type: asha, grace_period: 10, reduction_factor: 3}
resources: {cpu: 8, gpu: 1}
failure: {max_failures: 2}
