# sim section per preset; keys are those of orchnet/settings/sim.py
tiny: {}
quick: {}
paper: {}
