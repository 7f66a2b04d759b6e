# Section 4.3: REINFORCE on BASE / WIDE / DEEP (Table 3) plus a Hopf-oscillator CPG, episodic.
name: cpg
modules: [reinforce-base, reinforce-wide, reinforce-deep]
fixed: [cpg]
mode: episodic
bc_coef: ${agent.bc_coef}
weighting: ${agent.weighting}
# each window comes from the one module that acted for its episode (ratio 1 for it, ~0 for the others):
# V_i is fitted to the returns of its own windows, not pulled towards 0 by the others' (docs/losses.md)
value_loss: weighted
