description: >
  The paper's four ablations (two stages vs one; CPHC vs HCM; NLL vs L1 in the initial
  stage; distance-aware vs plain loss in the refinement stage) over three seeds, sized
  for 2 CPU cores: ResNet-18 at 128x256 on the synthetic set with a ZInD-like
  wall-distance profile. Each trial's two-stage model is scored with the paper's fixed
  0.2 m / 5 m policy and with thresholds searched on validation; the tables are on the
  test split.
trial:
  shared:
    data: "synthetic:n=480,seed=0,val_size=96,test_size=160"
    width: 256
    model: {backbone: resnet18, compression: cphc, rnn_hidden: 128, rnn_layers: 2}
    optim: {epochs: 6, batch_size: 8, lr: 0.0005}
    workers: 0
  overlays: 2
ablation:
  seeds: [0, 1, 2]
  variants:
    # the paper's four ablations
    base: {}
    hcm: {shared.model.compression: hcm}
    l1: {initial.loss.floor_loss: l1}
    plain: {refine.loss.distance_aware: false}   # plain L1 floor, no L_depth (Eq. 7 and 8 both off)
    # ours, beside them
    cphc_attn: {shared.model.compression: cphc-attn}
    floor_only: {refine.loss.nu: 0.0}           # depth-weighted floor loss alone, no L_depth
search:
  max_concurrent: 2
resources: {cpu: 1, gpu: 0}
failure: {max_failures: 1}
