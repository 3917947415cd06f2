# eval section per preset; keys are those of orchnet/settings/eval.py
tiny: {}
quick: {}
paper: {}
