# quick preset: each section belongs to one area of orchnet (see orchnet/settings/).
gt:
  r_th: 10.0
  window: 100
  warmup: 0
sim: {}
model: {}
train: {}
eval: {}
localize: {}
