# train section per preset; keys are those of orchnet/settings/train.py
# paper: Barros et al., section IV-C (AdamW lr 1e-4, wd 5e-4, 100 epochs, one anchor a step, 20 negatives, m = 0.5).
tiny:
  epochs: 2
  anchors_per_step: 4
  negatives: 4
  lr: 1.0e-3
  checkpoint_every: 5
  val_every: 1
quick:
  epochs: 4
  anchors_per_step: 8
  negatives: 6
  lr: 1.0e-3
  checkpoint_every: 25
  val_every: 2
paper:
  epochs: 100
  anchors_per_step: 1
  negatives: 20
  lr: 1.0e-4
  checkpoint_every: 500
  val_every: 5
