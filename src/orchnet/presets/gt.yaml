# Loop ground truth per preset (paper: r_th = 10 m, window = 600 frames).
tiny:
  r_th: 10.0
  window: 20
quick:
  r_th: 10.0
  window: 100
paper:
  r_th: 10.0
  window: 600
