# The modern SAC (torchrl's recipe: state-dependent std, two Q, 256 x 256) mixed with the paper's RBF modules.
name: sac2_rbf
modules: [sac2-nn256, sac-rbf, dpg-rbf, reinforce-rbf]
fixed: []
mode: stepwise
bc_coef: ${agent.bc_coef}
weighting: ${agent.weighting}
value_loss: ${agent.value_loss}
