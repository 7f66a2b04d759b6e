# The original CLIS: episodic selection and the truncated ratio min(prod pi_i / pi_selected, C).
name: clis_original
modules: [sac-nn, sac-rbf, dpg-nn, dpg-rbf, reinforce-nn, reinforce-rbf]
fixed: []
mode: episodic
bc_coef: 0.0
weighting: truncated
value_loss: ${agent.value_loss}
