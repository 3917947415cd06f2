# eval section per preset; keys are those of orchnet/settings/evaluation.py (EvalConfig).
# The protocol itself (window, r_th) comes from the gt section, so presets differ little here.
tiny:
  scancontext:
    candidates: 10
quick:
  scancontext:
    candidates: 10
paper:
  scancontext:
    candidates: 10
