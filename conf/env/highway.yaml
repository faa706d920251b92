# highway-env 1.12, with the 259-dim MetaDrive-layout observation computed by mope.
backend: highway
# Simulation frequency (Hz) and policy frequency (Hz): 10 Hz control matches MetaDrive's 0.1 s step.
simulation_frequency: 10
policy_frequency: 10
