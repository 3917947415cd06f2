# train section per preset; keys are those of orchnet/settings/train.py
tiny: {}
quick: {}
paper: {}
