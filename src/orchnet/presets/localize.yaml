# localize section per preset; keys are those of orchnet/settings/localize.py
tiny: {}
quick: {}
paper: {}
