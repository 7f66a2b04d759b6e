# The paper's CLIS baseline: CRAIL with eta = 0 (the same importance weights as crail).
name: clis
modules: [sac-nn, sac-rbf, dpg-nn, dpg-rbf, reinforce-nn, reinforce-rbf]
fixed: []
mode: stepwise
bc_coef: 0.0
weighting: ${agent.weighting}
value_loss: ${agent.value_loss}
