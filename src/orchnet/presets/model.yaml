# model section per preset; keys are those of orchnet/settings/model.py
tiny: {}
quick: {}
paper: {}
