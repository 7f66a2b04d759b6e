# One module trained alone (the paper's per-module baselines): experiment.module=sac-nn
name: single_${experiment.module}
module: sac-nn
modules: ["${experiment.module}"]
fixed: []
mode: stepwise
bc_coef: 0.0                 # pi_bar = pi_i: the KL is 0
weighting: ${agent.weighting}
value_loss: ${agent.value_loss}
