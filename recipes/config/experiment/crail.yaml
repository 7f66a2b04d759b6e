# Section 4.1: the six modules {SAC, DPG, REINFORCE} x {NN, RBF}, stepwise, with BC.
name: crail
modules: [sac-nn, sac-rbf, dpg-nn, dpg-rbf, reinforce-nn, reinforce-rbf]
fixed: []
mode: stepwise
bc_coef: ${agent.bc_coef}
weighting: ${agent.weighting}
value_loss: ${agent.value_loss}
